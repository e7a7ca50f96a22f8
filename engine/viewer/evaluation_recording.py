"""`tools/evaluate.py … --record eval.rrd`: GT and reconstruction side by side, coloured by error.

Entities (static): gt/obj_<id> (GT vertices coloured by distance to the reconstruction),
reconstruction/obj_<id> (reconstructed vertices coloured by distance to the GT), legend (the
colour scale, as metrics.md gives it). The default layout shows the two in linked 3D views.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kernels.common.atomic_io import atomic_path
from engine.evaluation.error_meshes import legend_markdown


def record_evaluation(path: str | Path, errors: list, summary: dict) -> Path:
    """Write a rerun recording of `errors` (engine.evaluation.error_meshes.ObjectErrors) atomically."""
    try:
        import rerun as rr
        import rerun.blueprint as rrb
    except ImportError as error:
        from engine.viewer.recorder import ViewerError
        raise ViewerError(f"--record needs the rerun-sdk package ({error}); install it with "
                          "`pip install -e '.[viewer]'`") from None
    from engine.viewer.rerun_recorder import mesh_archetype

    path = Path(path)
    # Both views look from the same eye (above and in front of the GT objects, z up) so the two
    # sides line up.
    vertices = np.concatenate([np.asarray(item.gt.vertices) for item in errors]) if errors else np.zeros((1, 3))
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre, size = 0.5 * (low + high), float(np.max(high - low)) or 1.0
    eye = rrb.EyeControls3D(position=centre + size * np.array([-0.9, -1.3, 0.9]), look_target=centre, eye_up=(0, 0, 1))
    blueprint = rrb.Blueprint(rrb.Vertical(
        rrb.Horizontal(rrb.Spatial3DView(origin="gt", name="ground truth: distance to the reconstruction",
                                         eye_controls=eye),
                       rrb.Spatial3DView(origin="reconstruction", name="reconstruction: distance to the GT",
                                         eye_controls=eye)),
        rrb.TextDocumentView(origin="legend", name="colour scale"), row_shares=[4, 1]), collapse_panels=True)
    with atomic_path(path) as tmp:
        stream = rr.RecordingStream("priormap-evaluation")
        stream.save(tmp, default_blueprint=blueprint)
        for side in ("gt", "reconstruction"):
            stream.log(side, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for item in errors:
            stream.log(f"gt/obj_{item.instance_id}", mesh_archetype(item.gt), static=True)
            if item.reconstruction is not None:
                stream.log(f"reconstruction/obj_{item.instance_id}", mesh_archetype(item.reconstruction), static=True)
        stream.log("legend", rr.TextDocument(legend_markdown(summary), media_type=rr.MediaType.MARKDOWN), static=True)
        stream.flush()
        stream.disconnect()
    return path
