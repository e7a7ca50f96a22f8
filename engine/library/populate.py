"""Fill an object library: entries fitted to renders of meshes, or made from a run's object models.

What `priormap-build-library` (`engine.cli.build_library`) and the priors benchmark call. Renders
of meshes come from the caller's `MeshRendererFactory` (`engine.library.views`; MuJoCo's is
`engine.benchmarks.scene_data.mujoco_renderer_factory`, engine core does not import scenes).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Sequence

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from engine.library.fit import MeshFitConfig, fit_mesh_entry, mesh_sources
from engine.library.from_run import RunEntryConfig, entries_from_run
from engine.library.store import Library, LibraryEntry
from engine.library.views import MeshRendererFactory
from kernels.common.progress_log import PeriodicLog, on_terminal


@dataclasses.dataclass(frozen=True)
class AddedEntry:
    """An entry written to a library."""

    entry: LibraryEntry
    path: Path
    """Its folder in the library."""
    final_loss: float | None = None
    """Total loss of the last fitting step (mesh entries), None for run entries."""

    def describe(self) -> str:
        text = f"  {self.path}  ({self.entry.category}, {len(self.entry.points)} points)"
        return text if self.final_loss is None else text + f" final loss {self.final_loss:.4f}"


def _progress(enabled: bool) -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[status]}"), TimeElapsedColumn(), disable=not enabled)


def _refuse_existing(library: Library, names: list[str], overwrite: bool) -> None:
    existing = [name for name in names if name in library and not overwrite]
    if existing:
        raise ValueError(f"entries {existing} exist in {library.root} (pass --overwrite to replace them)")


def _add(library: Library, entry: LibraryEntry, overwrite: bool, final_loss: float | None = None) -> AddedEntry:
    library.add(entry, overwrite=overwrite)
    return AddedEntry(entry, library.path(entry.name), final_loss)


def add_mesh_entries(library: Library, paths: Sequence[str | os.PathLike], config: MeshFitConfig, descriptor,
                     renderer_factory: MeshRendererFactory, *, category: str | None = None, overwrite: bool = False,
                     progress: bool = False) -> list[AddedEntry]:
    """One entry per mesh of `paths` (generated scene or sequence folders, whose scene.json objects
    have canonical meshes, and mesh files of `category`): render, fit, describe, store. Existing
    entries are an error unless `overwrite`."""
    sources = mesh_sources(paths, category)
    _refuse_existing(library, [source.name for source in sources], overwrite)
    added = []
    steps_total = config.fit.steps
    # to a log file (no terminal) the bar shows nothing for minutes: a line every 30 s instead
    log = None if on_terminal() else PeriodicLog("fit meshes", total=len(sources))
    with _progress(progress and log is None) as bar:
        objects = bar.add_task("objects", total=len(sources), status="")
        steps = bar.add_task("fit", total=steps_total, status="")
        for source in sources:
            bar.reset(steps, total=steps_total, status=source.name)

            def on_step(step, loss, name=source.name):
                bar.update(steps, completed=step + 1, status=f"{name} loss {loss:.3f}")
                if log is not None:
                    log.set(len(added), f"{name} step {step + 1}/{steps_total} loss {loss:.3f}")

            entry, fitted = fit_mesh_entry(source, config, descriptor, on_step=on_step,
                                           renderer_factory=renderer_factory)
            added.append(_add(library, entry, overwrite, fitted["loss"]))
            bar.update(objects, advance=1)
            if log is not None:
                log.set(len(added), f"added {entry.name}")
    if log is not None:
        log.close()
    return added


def add_run_entries(library: Library, run_dir: str | os.PathLike, config: RunEntryConfig, descriptor, *,
                    prefix: str | None = None, overwrite: bool = False, progress: bool = False) -> list[AddedEntry]:
    """One entry per object model of a reconstruction run folder (config.json + checkpoint.npz),
    named after `prefix` (default: the run folder's name). Existing entries are an error unless `overwrite`."""
    with _progress(progress) as bar:
        task = bar.add_task("objects", total=None, status="")
        entries = entries_from_run(run_dir, config, descriptor, name_prefix=prefix,
                                   on_object=lambda instance, status: bar.update(task, advance=1,
                                                                                 status=f"{instance} {status}"))
    _refuse_existing(library, [entry.name for entry in entries], overwrite)
    return [_add(library, entry, overwrite) for entry in entries]
