"""Mesh entries built as independent tasks, one per mesh (Ray or serial: `engine.cluster`), and added
to the library by one writer: this process, through the store's locked add, as each fit finishes.

A task renders its mesh, fits the model and assembles the entry (`engine.library.fit.fit_mesh_entry`)
and returns the entry; nothing in a worker writes to the library. The fit is seeded by the same
`FitConfig.seed` whatever the worker, so an entry built here has the bytes of the serial build's
(`tools/build_library.py meshes` with `--workers 1`), provenance timestamp aside.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

from engine.cluster import Outcome, Resources, Task, run_tasks


@dataclasses.dataclass(frozen=True)
class BuiltEntry:
    """What one mesh task sends back."""

    entry: object
    """The LibraryEntry (not yet in the library)."""
    final_loss: float
    """Total loss of the fit's last step."""


def fit_mesh_task(source, config, descriptor_factory: Callable[[], object], renderer_factory) -> BuiltEntry:
    """One mesh -> one entry, in a worker. descriptor_factory builds the descriptor there (a CLIP
    model is loaded where it runs, not shipped); renderer_factory is a module-level
    `MeshRendererFactory` (engine never imports the MuJoCo renderer itself)."""
    from engine.library.fit import fit_mesh_entry

    entry, fitted = fit_mesh_entry(source, config, descriptor_factory(), renderer_factory=renderer_factory)
    return BuiltEntry(entry, float(fitted["loss"]))


def build_mesh_entries(sources: Sequence, config, library, *, descriptor_factory: Callable[[], object],
                       renderer_factory, overwrite: bool = False, workers: int = 1, address: str | None = None,
                       resources: Resources = Resources(), progress: bool = True,
                       log: Callable[[str], None] = print) -> dict[str, Outcome]:
    """Fit every `sources` mesh as its own task and add each entry to `library` as it arrives.

    Returns {entry name: Outcome}; a failed outcome (the fit raised, the worker died more than
    `resources.max_retries` times, or the add was refused) carries its error and adds nothing."""
    existing = [s.name for s in sources if s.name in library and not overwrite]
    if existing:
        raise ValueError(f"entries {existing} exist in {library.root} (pass --overwrite to replace them)")

    def add(outcome: Outcome) -> None:
        if not outcome.ok:
            return
        try:
            library.add(outcome.value.entry, overwrite=overwrite)
        except Exception as error:  # noqa: BLE001 - one refused add must not lose the other entries
            outcome.ok, outcome.error = False, f"{type(error).__name__}: {error}"

    tasks = [Task(source.name, fit_mesh_task, (source, config, descriptor_factory, renderer_factory), resources)
             for source in sources]
    return run_tasks(tasks, workers=workers, address=address, progress=progress, description="fit meshes",
                     on_outcome=add, log=log)
