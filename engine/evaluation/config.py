"""Settings of the reconstruction evaluation (paper §4.1 "Metrics", supplementary "Evaluation metrics")."""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """How reconstructions are compared with ground-truth meshes."""

    thresholds_m: tuple[float, ...] = (0.005, 0.01, 0.05)
    """Completion-ratio thresholds, metres: the paper reports CR at 1 cm and 5 mm, vMAP at 1 cm and 5 cm."""
    object_density_per_m2: float = 1.0e5
    """Surface protocol: sample points per square metre on object meshes (1e5 = 10 per cm^2, a
    ~3 mm spacing, well under the 5 mm smallest threshold)."""
    scene_density_per_m2: float = 1.0e4
    """Surface protocol: sample points per square metre on the scene (1 per cm^2; rooms are ~100 m^2)."""
    max_points: int = 2_000_000
    """Upper bound on the samples drawn from one mesh; a larger count is a clear error (lower the density)."""
    tau_object_m: float = 0.02
    """Seen-part culling tolerance for object meshes, metres (paper: 2 cm)."""
    tau_scene_m: float = 0.03
    """Seen-part culling tolerance for the scene mesh, metres (paper: 3 cm)."""
    frame_stride: int = 1
    """Use every n-th input frame for seen-part culling (1 = all frames, as the paper)."""
    object_face_max_edge_m: float = 0.01
    """Surface protocol: GT object meshes are subdivided to edges no longer than this (metres)
    before culling, so the kept "seen" faces follow the seen region to this resolution instead of
    keeping a whole large face (a box side) that was seen only in part."""
    scene_face_max_edge_m: float = 0.03
    """The same for the scene mesh, metres (coarser: walls and floors are large)."""
    seed: int = 0
    """Seed of the surface sampling (the same seed gives the same points, hence the same numbers)."""
    backend: str = "cpu"
    """'cpu' or 'gpu': where the visibility-culling kernel runs."""
    evaluate_scene: bool = True
    """Also evaluate the whole scene (background + objects) besides the per-object metrics."""

    def __post_init__(self) -> None:
        if not self.thresholds_m or any(not (t > 0) for t in self.thresholds_m):
            raise ValueError(f"thresholds_m must be positive distances in metres, got {self.thresholds_m}")
        object.__setattr__(self, "thresholds_m", tuple(float(t) for t in self.thresholds_m))
        for name in ("object_density_per_m2", "scene_density_per_m2", "object_face_max_edge_m",
                     "scene_face_max_edge_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("tau_object_m", "tau_scene_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 metres, got {getattr(self, name)}")
        if int(self.frame_stride) != self.frame_stride or self.frame_stride < 1:
            raise ValueError(f"frame_stride must be a positive integer, got {self.frame_stride}")
        if self.max_points < 1:
            raise ValueError(f"max_points must be positive, got {self.max_points}")
        if self.backend not in ("cpu", "gpu"):
            raise ValueError(f"backend must be 'cpu' or 'gpu', got {self.backend!r}")


def threshold_label(threshold_m: float) -> str:
    """'5mm', '1cm', '5cm', '2.5mm': the unit-suffixed name used in metric keys (cr_1cm_pct)."""
    millimetres = threshold_m * 1000.0
    if abs(millimetres / 10.0 - round(millimetres / 10.0)) < 1e-9 and millimetres >= 10.0:
        return f"{round(millimetres / 10.0)}cm"
    return f"{millimetres:g}mm"


def completion_ratio_key(threshold_m: float) -> str:
    return f"cr_{threshold_label(threshold_m)}_pct"
