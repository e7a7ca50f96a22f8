"""Benchmark batches: every (scene, method) pair as one task that reconstructs and evaluates, on Ray or
serially (`engine.cluster`); one table of all of them at the end. `tools/run_batch.py MANIFEST.json`.

Manifest (JSON; relative paths are taken from the manifest's folder, and every path must be visible
to every node that runs tasks: a shared filesystem):

    {"data": "data/benchmarks",          generated scenes go (or are reused) here
     "out": "runs/batch",                run folders <out>/<scene>/<method>/, batch.json, batch.md
     "scenes": [
       {"name": "smoke", "preset": "smoke", "seeds": [0, 1], "frames": 8, "width": 160, "height": 120},
       {"name": "mine", "spec": "my_scene.json", "frames": 40, "sequences": 2, "sequence": "seq1"},
       {"name": "replica_room0", "dataset": "/data/replica/room0", "frames": 200}],
     "methods": [
       {"name": "ours"}, {"name": "tsdf"},
       {"name": "ours + library", "method": "ours", "library": "libraries/smoke", "priors": {"mode": "gt"}}],
     "settings": {"preset": "fast", "config": {...} or "overrides.json", "backend": "cpu", "seed": 0,
                  "checkpoint_every": 10, "density": 10, "frame_stride": 1},
     "resources": {"num_cpus": 1, "num_gpus": 0, "memory_mb": 3000, "max_retries": 3, "tasks_per_worker": 0}}

Scenes: exactly one of `preset` (a generator preset), `spec` (a scene spec file) or `dataset` (an
existing sequence folder, any layout). Generated scenes take `seeds` (one scene per seed, named
`<name>_seed<s>` when there are several), `frames`, `width`, `height`, `sequences`, `rearranged`,
`noise`, and `sequence` (which of the generated sequences to map; default seq0). A scene folder is
generated once, by a task every pair of it waits for, under a lock (another batch generating the same
folder is waited for), and reused when it is complete. Methods: `method` ours or tsdf (default: the
name), and for ours a `library` (object priors), `priors` (fields of the priors config) and `config`
(MapperConfig overrides over the settings' ones); `scenes` restricts a method to the named scenes.
Settings: mapper preset, overrides, backend, mapping seed (default: each scene's seed), checkpoint
interval in frames, evaluation density (samples per cm^2) and culling frame stride. Resources, per
pair task (`engine.cluster.Resources`): CPU slots, GPU share (default 0.5 with backend gpu), memory
reserved for scheduling (MiB), re-runs after a worker died, tasks per worker process (0 = no
limit). Unknown keys and wrong types are refused up front with the field named.

A task whose worker dies is run again (`max_retries`) and resumes from the checkpoint its run folder
holds (same config, written by this batch); a task that raises (bad data, a refused config) is a
failed row with its error, and the other tasks still run. `resume=True` (`tools/run_batch.py
--resume`) continues the runs of an earlier, interrupted batch from their checkpoints.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Sequence

from engine.benchmarks.scene_data import Generation, ensure_generated
from engine.benchmarks.summary import columns, format_cell, summary_row
from engine.checkpoint import CheckpointError, read_header
from engine.cluster import After, ClusterError, Outcome, Resources, Task, add_arguments, run_tasks
from engine.config import ConfigError, load_config
from engine.evaluation.config import EvaluationConfig
from engine.library.store import Library, LibraryError
from engine.methods.base import METHODS
from kernels.common.atomic_io import write_json, write_text


class ManifestError(ValueError):
    """The manifest is malformed; the message names the file and the field."""


# ------------------------------------------------------------------------------------------ tasks
def generate_task(generation: Generation) -> str:
    return str(ensure_generated(generation, log=lambda message: None))


@dataclasses.dataclass(frozen=True)
class Pair:
    """One (scene, method) run: reconstruct, evaluate, summarise."""

    scene: str
    """Scene name in the table."""
    method: str
    """Method name in the table."""
    kind: str
    """'ours' or 'tsdf'."""
    config: Any
    """MapperConfig of the run (ours: library and priors included)."""
    run_dir: Path
    evaluation: Any
    """EvaluationConfig."""
    sequence: str = "seq0"
    """Sequence folder inside a generated scene (ignored for a given dataset)."""
    dataset: Path | None = None
    """An existing sequence folder (no generation)."""
    frames: int | None = None
    """Use only the first N frames (None: all)."""
    batch_id: str = dataclasses.field(default_factory=lambda: uuid.uuid4().hex)
    """Identifies the batch: a retry of the same batch resumes from the run folder's checkpoint."""
    resume: bool = False
    """Also resume checkpoints of other batches (continue an interrupted batch)."""
    extra_scores: Callable | None = None
    """Module-level callable (run_dir, sequence_dir) -> dict of extra row values (e.g. R&R scores)."""

    @property
    def key(self) -> str:
        return f"{self.scene} / {self.method}"

    @property
    def task_file(self) -> Path:
        """Beside the run folder (never inside it, which belongs to reconstruct): who runs the task, which
        attempt, which batch."""
        return self.run_dir.with_name(self.run_dir.name + ".task.json")

    @property
    def log_file(self) -> Path:
        return self.run_dir.with_name(self.run_dir.name + ".log")


def _record_attempt(pair: Pair) -> tuple[int, bool]:
    """Write the task file for this attempt; (attempt number, whether an attempt of this batch ran before)."""
    previous = {}
    if pair.task_file.is_file():
        try:
            previous = json.loads(pair.task_file.read_text())
        except (OSError, json.JSONDecodeError):
            previous = {}
    retry = previous.get("batch_id") == pair.batch_id
    attempt = int(previous.get("attempt", 0)) + 1 if retry else 1
    write_json(pair.task_file, {"batch_id": pair.batch_id, "attempt": attempt, "pid": os.getpid(),
                                "host": socket.gethostname(), "started_unix": time.time(), "scene": pair.scene,
                                "method": pair.method, "run_dir": str(pair.run_dir)})
    return attempt, retry


def _checkpointed_frames(run_dir: Path) -> int | None:
    """Frames the run folder's checkpoint holds (None when it cannot be read: the resume then decides)."""
    try:
        return int(read_header(run_dir / "checkpoint.npz")["mapper"]["frames_seen"])
    except (CheckpointError, KeyError, TypeError, ValueError):
        return None


def run_pair(pair: Pair, scene_folder: str | None = None) -> dict:
    """Reconstruct (resuming a checkpoint of this batch, or of any with `pair.resume`), evaluate, and
    return the table row with where and how it ran."""
    # Here, not at the top: they load Taichi and Warp, which a Ray batch's driver never needs.
    from engine.evaluation.report import write_outputs
    from engine.evaluation.run import evaluate_run
    from engine.run import RunError, reconstruct
    sequence = Path(pair.dataset) if pair.dataset is not None else Path(scene_folder) / pair.sequence
    pair.run_dir.parent.mkdir(parents=True, exist_ok=True)
    attempt, retry = _record_attempt(pair)
    with open(pair.log_file, "a", encoding="utf-8") as log_handle:
        def log(message: str) -> None:
            log_handle.write(f"{message}\n")
            log_handle.flush()

        log(f"attempt {attempt} on {socket.gethostname()} pid {os.getpid()}: {pair.key} -> {pair.run_dir}")
        resumable = pair.kind == "ours" and (retry or pair.resume) and (pair.run_dir / "checkpoint.npz").is_file()
        resumed_at = _checkpointed_frames(pair.run_dir) if resumable else None
        started = time.perf_counter()
        run = None
        if resumable:
            try:
                run = reconstruct(sequence, pair.run_dir, config=pair.config, method=pair.kind, frames=pair.frames,
                                  resume=True, progress=False, log=log)
            except RunError as error:  # another config or frame count: start again
                log(f"not resuming: {error}")
                resumed_at = None
        if run is None:
            run = reconstruct(sequence, pair.run_dir, config=pair.config, method=pair.kind, frames=pair.frames,
                              progress=False, log=log, overwrite=True)  # the batch owns its run folders
        run_s = time.perf_counter() - started
        log("evaluating")
        metrics = evaluate_run(pair.run_dir, sequence, pair.evaluation, progress=log)
        write_outputs(metrics, pair.run_dir / "eval")
        row = summary_row(metrics, run.timings, pair.evaluation.thresholds_m)
        if pair.extra_scores is not None:
            row.update(pair.extra_scores(pair.run_dir, sequence))
        log("done")
    return {"row": row, "run": str(pair.run_dir), "sequence": str(sequence),
            "metrics": str(pair.run_dir / "eval" / "metrics.json"), "run_s": run_s,
            "evaluation_s": metrics["evaluation_time_s"], "timings_mean_ms": run.timings["mean"],
            "attempt": attempt, "resumed_at_frame": resumed_at}


def run_pairs(pairs: Sequence[Pair], generations: dict[str, Generation], *, workers: int = 1,
              address: str | None = None, resources: Resources = Resources(), progress: bool = True,
              on_row: Callable[[Pair, Outcome], None] | None = None, log: Callable[[str], None] = print
              ) -> dict[str, Outcome]:
    """Run every pair (after the generation of its scene, `generations[pair.scene]`, if any); returns
    {pair.key: Outcome}. on_row(pair, outcome) is called here as each pair finishes."""
    folders: dict[Path, str] = {}
    tasks = []
    for generation in dict.fromkeys(generations.values()):
        key = f"generate {generation.folder.name}"
        folders[generation.folder] = key
        tasks.append(Task(key, generate_task, (generation,), Resources(num_cpus=1, max_retries=resources.max_retries)))
    by_key = {}
    for pair in pairs:
        generation = generations.get(pair.scene)
        args = (pair,) if generation is None else (pair, After(folders[generation.folder]))
        tasks.append(Task(pair.key, run_pair, args, resources))
        by_key[pair.key] = pair
    if len(by_key) != len(pairs):
        raise ManifestError("two pairs share one scene and method name")

    def finished(outcome: Outcome) -> None:
        if on_row is not None and outcome.key in by_key:
            on_row(by_key[outcome.key], outcome)

    outcomes = run_tasks(tasks, workers=workers, address=address, progress=progress, description="batch",
                         on_outcome=finished, log=log)
    return {key: outcomes[key] for key in by_key}


# --------------------------------------------------------------------------------------- manifest
@dataclasses.dataclass(frozen=True)
class Manifest:
    path: str
    data_dir: Path
    out_dir: Path
    pairs: tuple[Pair, ...]
    generations: dict
    """{scene name: Generation} of generated scenes."""
    resources: Resources
    settings: dict
    """The settings as given (for the report)."""


_TOP = {"data", "out", "scenes", "methods", "settings", "resources"}
_SCENE = {"name", "preset", "spec", "dataset", "seeds", "frames", "width", "height", "sequences", "rearranged",
          "noise", "sequence"}
_METHOD = {"name", "method", "library", "priors", "config", "scenes"}
_SETTINGS = {"preset", "config", "backend", "seed", "checkpoint_every", "density", "frame_stride"}
_RESOURCES = {"num_cpus", "num_gpus", "memory_mb", "max_retries", "tasks_per_worker"}


class _Fields:
    """Typed reads of one manifest object; every error names the file and the field."""

    def __init__(self, where: str, data, allowed: set[str]):
        if not isinstance(data, dict):
            raise ManifestError(f"{where}: must be an object, got {type(data).__name__}")
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ManifestError(f"{where}: unknown field(s) {unknown} (known: {sorted(allowed)})")
        self.where, self.data = where, data

    def get(self, name: str, kind, default=None, required: bool = False, check=None, what: str = ""):
        if name not in self.data:
            if required:
                raise ManifestError(f"{self.where}.{name}: missing")
            return default
        value = self.data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            names = " or ".join(k.__name__ for k in kinds)
            raise ManifestError(f"{self.where}.{name}: must be {what or names}, got {value!r}")
        if check is not None and not check(value):
            raise ManifestError(f"{self.where}.{name}: must be {what}, got {value!r}")
        return value


def _merge(base: dict, overrides: dict) -> dict:
    merged = dict(base)
    for key, value in overrides.items():
        merged[key] = _merge(merged[key], value) if isinstance(value, dict) and isinstance(merged.get(key),
                                                                                          dict) else value
    return merged


def _path(value: str, base: Path) -> Path:
    path = Path(value).expanduser()
    return (path if path.is_absolute() else base / path).resolve()


def folder_name(name: str) -> str:
    """A table name as a folder name: runs of other characters than letters, digits and '._&-' become
    one '_' ('rearranged: mesh library, auto R&R' -> 'rearranged_mesh_library_auto_R&R')."""
    return re.sub(r"[^A-Za-z0-9._&-]+", "_", name).strip("_") or "_"


def load_manifest(source: str | os.PathLike | dict, *, base_dir: str | os.PathLike | None = None,
                  resume: bool = False) -> Manifest:
    """Validate a manifest (file or dict) and plan its pairs; ManifestError names the file and field.

    Relative paths are taken from the manifest file's folder (`base_dir`, default the current
    folder, for a dict)."""
    if isinstance(source, dict):
        where, data = "manifest", source
        base = Path(base_dir or os.getcwd()).resolve()
    else:
        where, base = str(source), Path(base_dir or Path(source).resolve().parent)
        try:
            data = json.loads(Path(source).read_text())
        except FileNotFoundError:
            raise ManifestError(f"{source}: file not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ManifestError(f"{source}: not readable JSON ({error})") from None
    top = _Fields(where, data, _TOP)
    text = lambda fields, name, **kw: fields.get(name, str, check=lambda v: bool(v.strip()),  # noqa: E731
                                                what="a non-empty string", **kw)
    positive = lambda fields, name, **kw: fields.get(name, int, check=lambda v: v > 0,  # noqa: E731
                                                    what="a positive integer", **kw)
    data_dir = _path(text(top, "data", default="data/benchmarks"), base)
    out_dir = _path(text(top, "out", default="runs/batch"), base)

    settings = _Fields(f"{where}: settings", top.get("settings", dict, default={}), _SETTINGS)
    preset = settings.get("preset", str, default="fast", check=lambda v: v in ("fast", "paper"),
                          what="'fast' or 'paper'")
    backend = settings.get("backend", str, default="cpu", check=lambda v: v in ("cpu", "gpu"), what="'cpu' or 'gpu'")
    mapping_seed = settings.get("seed", int, default=None)
    checkpoint_every = settings.get("checkpoint_every", int, default=None, check=lambda v: v >= 0,
                                    what="an integer >= 0 (frames; 0 = only at the end)")
    density = settings.get("density", (int, float), default=10.0, check=lambda v: v > 0,
                           what="a positive number (samples per cm^2)")
    frame_stride = positive(settings, "frame_stride", default=1)
    base_overrides = settings.get("config", (dict, str), default={})
    if isinstance(base_overrides, str):
        config_path = _path(base_overrides, base)
        try:
            loaded = json.loads(config_path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ManifestError(f"{settings.where}.config: cannot read {config_path} ({error})") from None
        base_overrides = loaded.get("mapper", loaded) if isinstance(loaded, dict) else loaded
        if not isinstance(base_overrides, dict):
            raise ManifestError(f"{settings.where}.config: {config_path} must hold a JSON object")

    resources_fields = _Fields(f"{where}: resources", top.get("resources", dict, default={}), _RESOURCES)
    number = (int, float)
    try:
        resources = Resources(
            num_cpus=float(resources_fields.get("num_cpus", number, default=1.0)),
            num_gpus=float(resources_fields.get("num_gpus", number, default=0.5 if backend == "gpu" else 0.0)),
            memory_mb=resources_fields.get("memory_mb", number, default=None),
            max_retries=resources_fields.get("max_retries", int, default=3),
            tasks_per_worker=resources_fields.get("tasks_per_worker", int, default=0))
    except ValueError as error:
        raise ManifestError(f"{resources_fields.where}: {error}") from None

    scenes = top.get("scenes", list, required=True, check=bool, what="a non-empty list")
    planned_scenes = []  # (name in the table, name in the manifest, Generation | None, dataset | None, sequence, frames)
    for index, raw in enumerate(scenes):
        fields = _Fields(f"{where}: scenes[{index}]", raw, _SCENE)
        name = text(fields, "name", required=True)
        sources = [key for key in ("preset", "spec", "dataset") if key in raw]
        if len(sources) != 1:
            raise ManifestError(f"{fields.where}: needs exactly one of preset, spec or dataset (got {sources or 'none'})")
        frames = positive(fields, "frames", default=None)
        if "dataset" in raw:
            extra = sorted(set(raw) & {"seeds", "width", "height", "sequences", "rearranged", "noise", "sequence"})
            if extra:
                raise ManifestError(f"{fields.where}: {extra} apply to generated scenes, not to a dataset")
            dataset = _path(text(fields, "dataset"), base)
            if not dataset.is_dir():
                raise ManifestError(f"{fields.where}.dataset: {dataset} is not a folder")
            planned_scenes.append((name, name, None, dataset, "", frames))
            continue
        if frames is None:
            raise ManifestError(f"{fields.where}.frames: missing (frames to generate)")
        if "preset" in raw:
            from scenes.spec import PRESET_DIR

            generator_source = text(fields, "preset")
            if not (PRESET_DIR / f"{generator_source}.json").is_file():
                known = sorted(p.stem for p in PRESET_DIR.glob("*.json"))
                raise ManifestError(f"{fields.where}.preset: unknown preset {generator_source!r} (known: {known})")
        else:
            from scenes.spec import SpecError, load_spec

            spec_path = _path(text(fields, "spec"), base)
            try:
                load_spec(spec_path)
            except (OSError, SpecError, ValueError) as error:
                raise ManifestError(f"{fields.where}.spec: {error}") from None
            generator_source = str(spec_path)
        seeds = fields.get("seeds", list, default=[0], check=lambda v: v and all(
            isinstance(s, int) and not isinstance(s, bool) for s in v), what="a non-empty list of integers")
        sequences = positive(fields, "sequences", default=1)
        rearranged = fields.get("rearranged", bool, default=False)
        generation_kw = dict(source=generator_source, data_dir=data_dir, frames=frames,
                             width=positive(fields, "width", default=320), height=positive(fields, "height", default=240),
                             sequences=sequences, rearranged=rearranged, noise=fields.get("noise", bool, default=False))
        sequence = text(fields, "sequence", default="seq0")
        valid = Generation(seed=0, **generation_kw).sequence_names
        if sequence not in valid:
            raise ManifestError(f"{fields.where}.sequence: {sequence!r} is not generated (sequences: {valid})")
        for seed in seeds:
            instance = name if len(seeds) == 1 else f"{name}_seed{seed}"
            planned_scenes.append((instance, name, Generation(seed=seed, **generation_kw), None, sequence, frames))
    names = [scene[0] for scene in planned_scenes]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ManifestError(f"{where}: scenes: names {repeated} occur more than once")

    methods = top.get("methods", list, required=True, check=bool, what="a non-empty list")
    planned_methods = []
    for index, raw in enumerate(methods):
        fields = _Fields(f"{where}: methods[{index}]", raw, _METHOD)
        name = text(fields, "name", required=True)
        kind = fields.get("method", str, default=name if name in METHODS else None,
                          check=lambda v: v in METHODS, what=f"one of {METHODS}")
        if kind is None:
            raise ManifestError(f"{fields.where}.method: missing (the name {name!r} is not one of {METHODS})")
        overrides = _merge(base_overrides, fields.get("config", dict, default={}))
        library = fields.get("library", str, default=None)
        priors = fields.get("priors", dict, default={})
        if kind == "tsdf" and (library or priors):
            raise ManifestError(f"{fields.where}: library and priors apply to method ours, not tsdf")
        if library is not None:
            library_path = _path(library, base)
            try:
                if not Library(library_path, create=False).names():
                    raise LibraryError(f"{library_path}: no entries")
            except LibraryError as error:
                raise ManifestError(f"{fields.where}.library: {error}") from None
            priors = {**priors, "library": str(library_path)}
        if priors:
            overrides = _merge(overrides, {"priors": priors})
        if checkpoint_every is not None:
            overrides = _merge(overrides, {"checkpoint": {"every_n_frames": checkpoint_every}})
        only = fields.get("scenes", list, default=None, check=lambda v: all(isinstance(s, str) for s in v),
                          what="a list of scene names")
        if only is not None:
            unknown = sorted(set(only) - set(names) - {scene[1] for scene in planned_scenes})
            if unknown:
                raise ManifestError(f"{fields.where}.scenes: unknown scenes {unknown} (known: {names})")
        planned_methods.append((name, kind, overrides, only, fields.where))
    method_names = [m[0] for m in planned_methods]
    repeated = sorted({n for n in method_names if method_names.count(n) > 1})
    if repeated:
        raise ManifestError(f"{where}: methods: names {repeated} occur more than once")

    evaluation = EvaluationConfig(object_density_per_m2=float(density) * 1e4, frame_stride=frame_stride,
                                  backend=backend, evaluate_scene=False, seed=mapping_seed or 0)
    batch_id = uuid.uuid4().hex
    pairs, generations = [], {}
    for instance, manifest_name, generation, dataset, sequence, frames in planned_scenes:
        scene_seed = generation.seed if generation is not None else 0
        for name, kind, overrides, only, method_where in planned_methods:
            if only is not None and instance not in only and manifest_name not in only:
                continue
            seed = mapping_seed if mapping_seed is not None else scene_seed
            try:
                config = load_config(overrides, preset=None if preset == "paper" else preset, backend=backend,
                                     seed=seed)
            except ConfigError as error:
                raise ManifestError(f"{method_where}: config: {error}") from None
            pairs.append(Pair(scene=instance, method=name, kind=kind, config=config,
                              run_dir=out_dir / folder_name(instance) / folder_name(name), evaluation=evaluation,
                              sequence=sequence or "seq0", dataset=dataset, frames=frames, batch_id=batch_id,
                              resume=resume))
            if generation is not None:
                generations[instance] = generation
    if not pairs:
        raise ManifestError(f"{where}: no (scene, method) pair to run (check methods[].scenes)")
    return Manifest(path=where, data_dir=data_dir, out_dir=out_dir, pairs=tuple(pairs), generations=generations,
                    resources=resources, settings={"preset": preset, "backend": backend, "seed": mapping_seed,
                                                   "checkpoint_every": checkpoint_every, "density": density,
                                                   "frame_stride": frame_stride, "config": base_overrides})


# ------------------------------------------------------------------------------------------ table
def summarise(pairs: Sequence[Pair], outcomes: dict[str, Outcome]) -> dict:
    """batch.json: one row per pair (metrics or error, where it ran, attempts) and per-method means
    over the pairs that finished."""
    rows = []
    for pair in pairs:
        outcome = outcomes[pair.key]
        row = {"scene": pair.scene, "method": pair.method, "status": "ok" if outcome.ok else "failed",
               "error": outcome.error, "worker": outcome.worker, "attempts": outcome.attempts,
               "seconds": outcome.seconds, "peak_rss_mb": outcome.peak_rss_mb, "run": str(pair.run_dir),
               "traceback": outcome.traceback}
        if outcome.ok:
            row.update(outcome.value["row"])
            row.update({key: outcome.value[key] for key in ("run_s", "evaluation_s", "resumed_at_frame")})
        rows.append(row)
    thresholds = pairs[0].evaluation.thresholds_m if pairs else ()
    keys = [key for key, _ in columns(thresholds)] + ["n_objects"]
    means = {}
    for method in dict.fromkeys(pair.method for pair in pairs):
        finished = [row for row in rows if row["method"] == method and row["status"] == "ok"]
        mean = {"n_ok": len(finished), "n_failed": sum(1 for r in rows if r["method"] == method) - len(finished)}
        for key in keys:
            values = [row[key] for row in finished if isinstance(row.get(key), (int, float)) and
                      not (isinstance(row[key], float) and math.isnan(row[key]))]
            mean[key] = sum(values) / len(values) if values else None
        means[method] = mean
    return {"rows": rows, "means": means, "evaluation": {"thresholds_m": list(thresholds)}}


def markdown(summary: dict) -> str:
    """Per-scene rows (a failed one shows its error), then the per-method means."""
    cols = columns(summary["evaluation"]["thresholds_m"])
    header = " | ".join(h for _, h in cols)
    lines = [f"| scene | method | {header} | status |", "|---|---|" + "---|" * (len(cols) + 1)]
    for row in summary["rows"]:
        if row["status"] == "ok":
            cells = [format_cell(key, row) for key, _ in cols]
            status = "ok" if row["attempts"] == 1 else f"ok ({row['attempts']} attempts)"
        else:
            cells = ["—"] * len(cols)
            status = f"failed: {str(row['error']).replace('|', '/')}"
        lines.append(f"| {row['scene']} | {row['method']} | " + " | ".join(cells) + f" | {status} |")
    lines += ["", "Means over the scenes each method finished:", "",
              f"| method | {header} | finished / failed |", "|---|" + "---|" * (len(cols) + 1)]
    for method, mean in summary["means"].items():
        cells = []
        for key, _ in cols:
            if key == "n_reconstructed":
                n = mean.get("n_reconstructed")
                cells.append("—" if n is None else f"{n:.1f}/{mean['n_objects']:.1f}")
            else:
                cells.append(format_cell(key, mean))
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {mean['n_ok']} / {mean['n_failed']} |")
    return "\n".join(lines) + "\n"


def run_manifest(manifest: Manifest, *, workers: int = 1, address: str | None = None, progress: bool = True,
                 log: Callable[[str], None] = print) -> dict:
    """Run every pair of the manifest, write <out>/batch.json and <out>/batch.md; returns the summary."""
    outcomes = run_pairs(manifest.pairs, manifest.generations, workers=workers, address=address,
                         resources=manifest.resources, progress=progress, log=log)
    summary = summarise(manifest.pairs, outcomes)
    summary["manifest"] = {"path": manifest.path, "settings": manifest.settings,
                           "resources": dataclasses.asdict(manifest.resources), "workers": workers,
                           "ray_address": address}
    write_json(manifest.out_dir / "batch.json", summary)
    write_text(manifest.out_dir / "batch.md", markdown(summary))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tools/run_batch.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("manifest", help="batch manifest, JSON (format above)")
    add_arguments(parser, "tasks")
    parser.add_argument("--resume", action="store_true",
                        help="continue the runs of an interrupted batch from their checkpoints")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    log = lambda message: print(message, file=sys.stderr)  # noqa: E731
    try:
        if args.workers < 1:
            raise ManifestError("--workers must be >= 1")
        manifest = load_manifest(args.manifest, resume=args.resume)
        log(f"{len(manifest.pairs)} runs, {len(set(manifest.generations.values()))} scenes to generate or reuse "
            f"-> {manifest.out_dir}")
        summary = run_manifest(manifest, workers=args.workers, address=args.ray_address,
                               progress=not args.no_progress, log=log)
    except (ManifestError, ClusterError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(markdown(summary))
    log(f"wrote {manifest.out_dir / 'batch.json'} and {manifest.out_dir / 'batch.md'}")
    failed = [row for row in summary["rows"] if row["status"] != "ok"]
    for row in failed:
        log(f"failed: {row['scene']} / {row['method']}: {row['error']} (log: {row['run']}.log)")
    return 2 if failed else 0
