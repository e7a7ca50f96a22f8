"""Host-side code that the production kernels and their float64 references share (numpy only).

Configs, constants, input checks and rules that run on the host: the Taichi and Warp modules use
them in production, and `kernels/reference` imports them so that the specification and the
implementation cannot drift apart. Nothing here imports taichi or warp.
"""
