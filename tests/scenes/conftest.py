"""Shared small generated scenes (generated once per test session: rendering is the slow part)."""
import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

SMALL = {"width": 160, "height": 120}


@pytest.fixture(scope="session")
def smoke_scene(tmp_path_factory):
    """Smoke preset, 160x120, 4 frames, one original sequence + the rearranged one, noise off."""
    from scenes.generator import generate_scene

    out = tmp_path_factory.mktemp("smoke")
    result = generate_scene("smoke", out, frames=4, seed=0, rearranged=True, progress=False, **SMALL)
    return result


def load_sequence(sequence_dir: Path) -> dict:
    """Parse a written sequence with numpy/imageio only (independent of the generator's code)."""
    manifest = json.loads((sequence_dir / "scene.json").read_text())
    frames = manifest["num_frames"]
    rows = [line.split(" ") for line in (sequence_dir / "traj_w_c.txt").read_text().splitlines()]
    poses = np.array([[float(x) for x in row] for row in rows]).reshape(-1, 4, 4)
    read = lambda kind, i: iio.imread(sequence_dir / kind / f"{kind}_{i}.png")  # noqa: E731
    return {
        "manifest": manifest, "poses": poses,
        "rgb": np.stack([read("rgb", i) for i in range(frames)]),
        "depth": np.stack([read("depth", i) for i in range(frames)]).astype(np.float64) / manifest["depth_scale"],
        "instance": np.stack([read("semantic_instance", i) for i in range(frames)]),
        "semantic": np.stack([read("semantic_class", i) for i in range(frames)]),
    }


def pixel_rays(manifest: dict) -> np.ndarray:
    """[H, W, 3] camera-frame rays with z = 1 through integer pixel centres."""
    K = manifest["intrinsics"]
    u, v = np.meshgrid(np.arange(manifest["width"], dtype=np.float64), np.arange(manifest["height"], dtype=np.float64))
    return np.stack([(u - K["cx"]) / K["fx"], (v - K["cy"]) / K["fy"], np.ones_like(u)], axis=-1)


@pytest.fixture(scope="session")
def preset_scenes(tmp_path_factory):
    """Every preset rendered tiny (64x48, 2 frames), each on first use: name -> GeneratedScene."""
    from scenes.generator import generate_scene

    class Scenes(dict):
        def __missing__(self, name):
            out = tmp_path_factory.mktemp(name)
            self[name] = generate_scene(name, out, frames=2, width=64, height=48, progress=False)
            return self[name]

    return Scenes()
