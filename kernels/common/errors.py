"""Errors shared by the kernel runtimes and the engine."""


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run on this machine (e.g. --backend gpu without CUDA)."""
