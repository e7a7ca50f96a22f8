"""Generated scenes for the benchmarks and MuJoCo renders of meshes for library building.

`engine.benchmarks` is the one engine package that imports `scenes` (engine core never does); this
module is where the benchmarks and `priormap-build-library` get the generator and the mesh
renderer from. Importing it does not import MuJoCo (`scenes` imports it when it renders).

Generated scenes are reused across benchmark runs: one folder per preset and settings,

    <data>/<preset>_<W>x<H>_<N>f_seed<S>[_<K>seq][_rearranged]/seq0, ..., seq<K-1>[, seq<K>_rearranged]

(`_<K>seq` only for K > 1 sequences), generated unless its last sequence's scene.json exists.
"""
from __future__ import annotations

from pathlib import Path

from engine.library.views import ImageRendererAdapter
from scenes.generator import REARRANGED_VARIANT, generate_scene
from scenes.mesh_views import mesh_view_renderer


def scene_folder(data_dir: str | Path, preset: str, *, frames: int, width: int, height: int, seed: int,
                 sequences: int = 1, rearranged: bool = False) -> Path:
    """The folder of a generated scene at these settings (module doc)."""
    name = f"{preset}_{width}x{height}_{frames}f_seed{seed}"
    if sequences > 1:
        name += f"_{sequences}seq"
    if rearranged:
        name += f"_{REARRANGED_VARIANT}"
    return Path(data_dir) / name


def ensure_scene(preset: str, data_dir: str | Path, *, frames: int, width: int, height: int, seed: int,
                 sequences: int = 1, rearranged: bool = False, log=print) -> Path:
    """The first sequence (seq0) of `preset` at these settings, generated unless already present; the
    scene folder is its parent, with seq1..seq<K-1> and, when `rearranged`, seq<K>_rearranged beside it."""
    folder = scene_folder(data_dir, preset, frames=frames, width=width, height=height, seed=seed,
                          sequences=sequences, rearranged=rearranged)
    last = f"seq{sequences}_{REARRANGED_VARIANT}" if rearranged else f"seq{sequences - 1}"
    if (folder / last / "scene.json").is_file():
        log(f"reusing {folder}")
    else:
        log(f"generating {preset}: {sequences} trajectories{' + rearranged' if rearranged else ''}, {frames} "
            f"frames at {width}x{height}, seed {seed} -> {folder}")
        generate_scene(preset, folder, frames=frames, seed=seed, width=width, height=height, sequences=sequences,
                       rearranged=rearranged, progress=False)
    return folder / "seq0"


def mujoco_renderer_factory(mesh, uv, texture, colour, one_sided):
    """`engine.library.views.MeshRendererFactory` of MuJoCo renders (`scenes.mesh_views`, headless EGL)."""
    return ImageRendererAdapter(mesh_view_renderer(mesh, uv, texture, colour, one_sided), "MuJoCo mesh renderer")
