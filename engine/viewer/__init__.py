"""Watching a run: a `RunRecorder` the run loop calls once per frame, and its rerun implementation.

    recorder = open_run_recorder(viewer="rerun", record="run.rrd", out_dir=RUN)   # None when both off
    recorder.begin(name, intrinsics, frames)
    recorder.log_frame(frame, object_boxes(mapper.records, names), step_row, timings)   # every frame
    recorder.log_meshes(frame_index, meshes)                                            # every --mesh-every
    recorder.finish(RUN)                                                                # final meshes, priors

Nothing here imports rerun until a recorder is opened: rerun-sdk is the optional extra `viewer`.
"""
from engine.viewer.objects import ObjectBox, object_boxes
from engine.viewer.recorder import RunRecorder, ViewerError, display_available, open_run_recorder

__all__ = ["ObjectBox", "RunRecorder", "ViewerError", "display_available", "object_boxes", "open_run_recorder"]
