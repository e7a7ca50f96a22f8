"""The project's conventions, written once: camera geometry, input checks, instance ids, atomic
writes and backend errors. numpy and the standard library only, so that `kernels`, `engine` and
`scenes` (which must not import `engine`) can all import it; `docs/conventions.md` lists each
convention and the module that implements it.

- `kernels.common.camera`: `Intrinsics`, poses (`check_rigid`, `nearest_rigid`, `look_at`),
  back-projection, projection, pixel rays, resampling between intrinsics, OpenCV <-> MuJoCo axes
- `kernels.common.inputs`: the `as_*` checks every kernel runs on its inputs
- `kernels.common.instances`: instance-id range and per-id pixel counts
- `kernels.common.atomic_io`: atomic file writes
- `kernels.common.errors`: `BackendUnavailable`
"""
