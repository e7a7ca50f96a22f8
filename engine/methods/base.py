"""The reconstruction-method protocol and the method registry.

A method turns the frames of a sequence into per-object meshes (and a background mesh). `engine.run`
drives any registered method through this protocol and writes the run folder; it never asks which
method it runs, only what the method can do (`Capabilities`).

    method = create_method(name, config, sequence, warp_device)
    for frame in sequence:
        report = method.step(frame)          # StepReport: timings, losses, events, log lines
    method.finish()                         # optional: end-of-stream work, {instance id: steps added}
    method.meshes(warp_device)              # {instance id: mesh or None}
    method.background_mesh(warp_device)     # mesh or None
    method.object_records()                 # the modelled objects' boxes (the viewer draws them)
    method.report()                         # {file name: JSON}, extra run-folder outputs
    method.state_dict() / load_state_dict(arrays, header)   # capabilities.resume only

Registering: `register_method(name, factory, capabilities=..., description=...)`, where
`factory(config, sequence, warp_device)` returns the method (or raises MethodError saying why it
cannot run on that sequence). The built-in methods register when their module is imported;
`BUILT_IN_METHODS` names those modules, so the list of methods is known without importing any
of them (and so without loading Taichi or Open3D).
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Protocol

BUILT_IN_METHODS = {
    "ours": "engine.mapper",
    "tsdf": "engine.baselines.tsdf",
}
"""Name -> module that registers the method when imported; a new baseline adds one line here."""

METHODS = tuple(BUILT_IN_METHODS)
"""Names of the built-in methods (the CLI's and the benchmarks' choices)."""


class MethodError(RuntimeError):
    """A method cannot run as asked (unknown name, input it cannot use, missing capability)."""


@dataclasses.dataclass(frozen=True)
class Capabilities:
    """What a method can do beyond the protocol's minimum (step and meshes)."""

    resume: bool = False
    """state_dict/load_state_dict work: runs checkpoint every `checkpoint.every_n_frames` frames and
    continue from the checkpoint with --resume."""
    mesh_snapshots: bool = False
    """Runs also write meshes every `meshing.every_n_frames` frames (meshes_frame_<i>/)."""
    no_resume_reason: str = ""
    """Why the method does not resume (said to whoever asks for --resume)."""


@dataclasses.dataclass
class StepReport:
    """What one `step(frame)` did."""

    frame_index: int
    """Index of the frame among those the method has seen (0, 1, ...)."""
    timings_ms: dict
    """Wall time per phase of the method, milliseconds (synchronised with the device)."""
    losses: dict | None = None
    """instance id -> (depth, colour, mask, total) loss terms of the frame's last optimisation step;
    None for a method without a training loss (then the frame writes no losses.jsonl row)."""
    created: list = dataclasses.field(default_factory=list)
    """Instance ids of the models created at this frame."""
    grew: list = dataclasses.field(default_factory=list)
    """Instance ids of the models whose box grew at this frame."""
    skipped: dict = dataclasses.field(default_factory=dict)
    """instance id -> mask pixels of objects seen too small to be modelled this frame."""
    priors: list = dataclasses.field(default_factory=list)
    """`engine.library.matching.PriorMatch` of each retrieval + registration attempted this frame."""
    messages: list = dataclasses.field(default_factory=list)
    """Lines for the run's log (what a user should see as it happens)."""

    def log_row(self) -> dict | None:
        """The frame's losses.jsonl row (without the frame number), None without a training loss."""
        if self.losses is None:
            return None
        return {"losses": {str(k): v for k, v in self.losses.items()}, "created": self.created,
                "grew": self.grew, "skipped": {str(k): v for k, v in self.skipped.items()},
                "priors": [match.to_json() for match in self.priors]}


class Method(Protocol):
    """The reconstruction-method protocol (module docstring)."""

    capabilities: Capabilities

    def step(self, frame) -> StepReport:
        """Take one `engine.datasets.Frame` into the reconstruction."""

    def finish(self) -> dict:
        """The stream has ended: work the method does before its final meshes; returns
        {instance id: optimisation steps added} ({} for a method with nothing to do). Optional: the
        run skips a method without it."""

    def meshes(self, warp_device: str = "cpu") -> dict:
        """instance id -> coloured world-frame mesh (None, or left out, where none holds a surface yet)."""

    def background_mesh(self, warp_device: str = "cpu"):
        """The background's (instance 0) world-frame mesh, or None."""

    def object_records(self) -> list:
        """The objects modelled so far, each with `instance_id`, its box `lower`/`upper` in the object
        frame, the world -> object `rotation`/`translation` and `prior_entry` (engine.objects.ObjectRecord);
        [] for a method without per-object boxes. The viewer draws them."""

    def report(self) -> dict[str, Any]:
        """Extra run-folder outputs: file name -> JSON-serialisable content (e.g. priors.json)."""

    def state_dict(self) -> tuple[dict, dict]:
        """(arrays, JSON header) holding everything needed to continue the run (capabilities.resume)."""

    def load_state_dict(self, arrays: dict, header: dict) -> None:
        """Continue from a `state_dict` (capabilities.resume)."""


Factory = Callable[..., Method]
"""factory(config: engine.config.MapperConfig, sequence: engine.datasets Sequence, warp_device: str)."""


@dataclasses.dataclass(frozen=True)
class MethodInfo:
    """A registered method."""

    name: str
    factory: Factory
    capabilities: Capabilities
    description: str
    """One line for help texts."""

    def create(self, config, sequence, warp_device: str = "cpu") -> Method:
        return self.factory(config, sequence, warp_device)


_REGISTRY: dict[str, MethodInfo] = {}


def register_method(name: str, factory: Factory, *, capabilities: Capabilities = Capabilities(),
                    description: str = "") -> MethodInfo:
    """Make `factory` available as method `name` (`reconstruct(..., method=name)`)."""
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"method name must be letters, digits, '_' or '-', got {name!r}")
    existing = _REGISTRY.get(name)
    if existing is not None and existing.factory is not factory:
        raise ValueError(f"method {name!r} is already registered (by {existing.factory.__module__})")
    info = MethodInfo(name, factory, capabilities, description)
    _REGISTRY[name] = info
    return info


def method_names() -> tuple[str, ...]:
    """The built-in methods, then those registered from elsewhere."""
    return METHODS + tuple(sorted(set(_REGISTRY) - set(METHODS)))


def method_info(name: str) -> MethodInfo:
    """The registration of method `name` (importing a built-in method's module on first use)."""
    if name not in _REGISTRY and name in BUILT_IN_METHODS:
        importlib.import_module(BUILT_IN_METHODS[name])
    if name not in _REGISTRY:
        raise MethodError(f"--method must be one of {method_names()}, got {name!r}")
    return _REGISTRY[name]


def create_method(name: str, config, sequence, warp_device: str = "cpu") -> Method:
    """A fresh instance of method `name` for `sequence` (MethodError if it cannot run on it)."""
    return method_info(name).create(config, sequence, warp_device)
