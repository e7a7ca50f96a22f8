"""Independent tasks run in this process, or as Ray tasks on a local or remote Ray cluster.

One code path for a laptop and a cluster (issue 16):

* `workers=1` and no address: every task runs here, in order, and Ray is never imported;
* `workers=N > 1`: a local Ray instance is started with N task slots (`ray.init(address="local")`);
* `address="auto" | "HOST:PORT" | "ray://HOST:PORT"`: a running cluster (`ray start --head`); its
  resources decide how many tasks run at once.

A task is a module-level function and its arguments (Ray pickles the function by reference, so its
module must be importable on every node). An argument `After("key")` stands for the result of
another task, which then runs first (in Ray: an object reference, resolved before the task starts).
Resources are declared per task (CPUs, fractional GPUs, memory). A task whose worker process dies
is run again up to `max_retries` times (Ray's system-failure retries); an exception raised by the
task is a result, never retried: it is reported with its message and the other tasks go on. A
task whose dependency failed fails with that error, without running.

Progress: a bar with done / running / failed counts. In Ray a small actor (0 CPUs) hears each
task's start (its key, PID and host), which gives the running count and each outcome's attempts.
"""
from __future__ import annotations

import dataclasses
import math
import os
import socket
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable

LOCAL_OBJECT_STORE_BYTES = 512 * 1024 ** 2
"""Object store of an automatically started local Ray instance: results are small (rows, entries)."""


class ClusterError(RuntimeError):
    """Ray is missing, or the cluster cannot be reached or cannot run the tasks as declared."""


@dataclasses.dataclass(frozen=True)
class Resources:
    """What one task asks the scheduler for (Ray's `num_cpus`, `num_gpus`, `memory`)."""

    num_cpus: float = 1.0
    """CPU slots the task holds (Ray schedules by them; the task's threads are not pinned)."""
    num_gpus: float = 0.0
    """GPU share: 0.5 lets two tasks share one card."""
    memory_mb: float | None = None
    """Memory reserved for scheduling, MiB (None: no reservation)."""
    max_retries: int = 3
    """Re-runs after the worker process died (killed, out of memory, node lost); exceptions are not retried."""
    tasks_per_worker: int = 0
    """Tasks one worker process runs before Ray replaces it (Ray's max_calls; 0 = no limit). A reused
    worker keeps Taichi's loaded kernels (tens of seconds saved per task) but also what the runs
    before left allocated."""

    def __post_init__(self):
        if not self.num_cpus >= 0 or not self.num_gpus >= 0 or (self.num_cpus == 0 and self.num_gpus == 0):
            raise ValueError(f"a task needs num_cpus >= 0 and num_gpus >= 0, not both 0 (got {self.num_cpus}, "
                             f"{self.num_gpus})")
        if self.num_gpus > 1 and self.num_gpus != int(self.num_gpus):
            raise ValueError(f"num_gpus above 1 must be a whole number of cards, got {self.num_gpus}")
        if self.memory_mb is not None and not self.memory_mb > 0:
            raise ValueError(f"memory_mb must be positive MiB, got {self.memory_mb}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.tasks_per_worker < 0:
            raise ValueError(f"tasks_per_worker must be >= 0 (0 = no limit), got {self.tasks_per_worker}")

    def ray_options(self) -> dict:
        options = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus, "max_retries": self.max_retries,
                   "retry_exceptions": False}
        if self.tasks_per_worker:
            options["max_calls"] = self.tasks_per_worker
        if self.memory_mb is not None:
            options["memory"] = int(self.memory_mb * 1024 ** 2)
        return options


@dataclasses.dataclass(frozen=True)
class After:
    """Placeholder argument: the result of the task called `key`."""

    key: str


@dataclasses.dataclass(frozen=True)
class Task:
    key: str
    """Unique name (progress, outcomes, errors)."""
    function: Callable
    """Module-level function (importable on every node)."""
    args: tuple = ()
    """Positional arguments; `After(key)` entries are replaced by that task's result."""
    resources: Resources = Resources()


@dataclasses.dataclass
class Outcome:
    key: str
    ok: bool
    value: Any = None
    """The function's return value (ok only)."""
    error: str | None = None
    """'ExceptionType: message' of a failed task, or why it did not run."""
    traceback: str | None = None
    seconds: float = 0.0
    """Wall time of the function call (the last attempt)."""
    attempts: int = 1
    """Times the task started (more than 1 when a worker died and Ray ran it again)."""
    worker: str | None = None
    """'host:pid' of the process that ran the last attempt."""
    peak_rss_mb: float | None = None
    """Peak resident memory of that process so far, MiB (a reused Ray worker: over all its tasks)."""


@dataclasses.dataclass(frozen=True)
class _Failed:
    """A failed task's result as it travels to the tasks that needed it."""

    key: str
    error: str
    traceback: str
    seconds: float
    worker: str


@dataclasses.dataclass(frozen=True)
class _Done:
    """A finished task's result as it travels to this process and to the tasks that need it."""

    value: Any
    seconds: float
    worker: str
    peak_rss_mb: float


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _call(key: str, function: Callable, tracker, *args):
    """Runs in the worker: the task's function, its exception turned into a _Failed result. The
    arguments come one by one: Ray resolves object references only among top-level arguments."""
    if tracker is not None:
        tracker.started.remote(key, socket.gethostname(), os.getpid())
    failed = next((arg for arg in args if isinstance(arg, _Failed)), None)
    if failed is not None:
        return _Failed(key, f"needs {failed.key}, which failed: {failed.error}", failed.traceback, 0.0, _worker_name())
    args = tuple(arg.value if isinstance(arg, _Done) else arg for arg in args)
    started = time.perf_counter()
    try:
        value = function(*args)
        return _Done(value, time.perf_counter() - started, _worker_name(), _peak_rss_mb())
    except Exception as error:  # noqa: BLE001 - a task's failure is its result; the batch goes on
        return _Failed(key, f"{type(error).__name__}: {error}", traceback.format_exc(),
                       time.perf_counter() - started, _worker_name())


def _outcome(key: str, result, attempts: int = 1) -> Outcome:
    if isinstance(result, _Failed):
        return Outcome(key, False, error=result.error, traceback=result.traceback, seconds=result.seconds,
                       attempts=attempts, worker=result.worker)
    return Outcome(key, True, value=result.value, seconds=result.seconds, attempts=attempts, worker=result.worker,
                   peak_rss_mb=result.peak_rss_mb)


def _ordered(tasks: Iterable[Task]) -> list[Task]:
    """Tasks with every dependency before its dependents; unknown keys and cycles are errors."""
    tasks = list(tasks)
    by_key = {task.key: task for task in tasks}
    if len(by_key) != len(tasks):
        raise ValueError("task keys must be unique")
    order, state = [], {}

    def visit(task: Task, path: tuple):
        if state.get(task.key) == "done":
            return
        if task.key in path:
            raise ValueError(f"tasks depend on each other in a cycle: {' -> '.join(path + (task.key,))}")
        for arg in task.args:
            if isinstance(arg, After):
                if arg.key not in by_key:
                    raise ValueError(f"task {task.key!r} needs unknown task {arg.key!r}")
                visit(by_key[arg.key], path + (task.key,))
        state[task.key] = "done"
        order.append(task)

    for task in tasks:
        visit(task, ())
    return order


def add_arguments(parser, what: str = "tasks") -> None:
    """The --workers / --ray-address flags of every command that can run on Ray."""
    parser.add_argument("--workers", type=int, default=1,
                        help=f"{what} at once on a local Ray instance (count; 1 = serially here, without Ray)")
    parser.add_argument("--ray-address", default=None,
                        help="run on a Ray cluster: auto, HOST:PORT or ray://HOST:PORT (README 'Running at scale')")


def uses_ray(workers: int, address: str | None) -> bool:
    return address is not None or workers > 1


def run_tasks(tasks: Iterable[Task], *, workers: int = 1, address: str | None = None, progress: bool = True,
              description: str = "tasks", on_outcome: Callable[[Outcome], None] | None = None,
              log: Callable[[str], None] = print) -> dict[str, Outcome]:
    """Run every task (serially without Ray, or on Ray: module doc); {key: Outcome} once all are done.

    on_outcome(outcome) is called in this process as each task finishes (e.g. the one writer that
    adds results to a library)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    ordered = _ordered(tasks)
    with _Progress(len(ordered), description, progress) as bar:
        if not uses_ray(workers, address):
            return _run_serial(ordered, bar, on_outcome)
        return _run_ray(ordered, workers, address, bar, on_outcome, log)


def _run_serial(tasks: list[Task], bar: "_Progress", on_outcome) -> dict[str, Outcome]:
    results, outcomes = {}, {}
    for task in tasks:
        bar.update(outcomes, running=1)
        args = tuple(results[a.key] if isinstance(a, After) else a for a in task.args)
        results[task.key] = _call(task.key, task.function, None, *args)
        outcomes[task.key] = _outcome(task.key, results[task.key])
        if on_outcome is not None:
            on_outcome(outcomes[task.key])
        bar.update(outcomes, running=0)
    return outcomes


def repository_root() -> Path:
    """The folder holding the `engine` package this driver imported (put on the workers' path)."""
    return Path(__file__).resolve().parents[1]


def worker_environment() -> dict[str, str]:
    """Environment variables every Ray worker gets: this checkout on PYTHONPATH (so workers import the
    driver's code, not another installed copy), headless rendering settings as the driver has them."""
    paths = [str(repository_root())] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    env = {"PYTHONPATH": os.pathsep.join(dict.fromkeys(paths))}
    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "PRIORMAP_TAICHI_PROFILE"):
        if name in os.environ:
            env[name] = os.environ[name]
    return env


def connect(workers: int, address: str | None, log: Callable[[str], None] = print, cpus_per_task: float = 1.0):
    """Initialise Ray once (module doc): a local instance gets `workers` x `cpus_per_task` CPU slots, so
    that `workers` tasks run at once; an already initialised Ray (e.g. a test's) is used as it is."""
    try:
        import ray
    except ImportError:
        raise ClusterError("--workers > 1 and --ray-address need Ray: pip install 'priormap[batch]' "
                           "(or pip install ray)") from None
    if ray.is_initialized():
        return ray
    try:
        if address is None:
            slots = max(1, math.ceil(workers * cpus_per_task))
            log(f"starting a local Ray instance with {slots} CPU slots")
            start_local(slots)
        else:
            log(f"connecting to the Ray cluster at {address}")
            ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": worker_environment()})
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise ClusterError(f"cannot start or reach Ray (--ray-address {address or 'local'}): {error}") from None
    return ray


def start_local(num_cpus: int, num_gpus: int | None = None):
    """A new local Ray instance (never one started by `ray start`) with `num_cpus` task slots, quiet
    workers (their output goes to Ray's log files) and a small object store."""
    import ray

    return ray.init(address="local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
                    log_to_driver=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                    runtime_env={"env_vars": worker_environment()})


def _tracker_class(ray):
    @ray.remote(num_cpus=0)
    class TaskTracker:
        """Hears every task start: attempts per key and the worker of the latest one."""

        def __init__(self):
            self.starts: dict[str, dict] = {}

        def started(self, key: str, host: str, pid: int) -> None:
            record = self.starts.setdefault(key, {"attempts": 0})
            record.update(attempts=record["attempts"] + 1, host=host, pid=pid, since=time.time())

        def snapshot(self) -> dict[str, dict]:
            return self.starts

    return TaskTracker


def _check_resources(ray, tasks: list[Task], address: str | None, log) -> None:
    """A task asking for more than the cluster has would wait forever: an error on a local instance,
    a warning on a cluster (an autoscaler may still add the nodes)."""
    total = ray.cluster_resources()
    for task in tasks:
        for name, need in (("CPU", task.resources.num_cpus), ("GPU", task.resources.num_gpus)):
            if need > total.get(name, 0.0):
                message = (f"task {task.key!r} asks for {need:g} {name}s but the Ray cluster has "
                           f"{total.get(name, 0.0):g}")
                if address is None:
                    raise ClusterError(message + ": it would wait forever")
                log(f"warning: {message}; it waits until a node with them joins")


def _run_ray(tasks: list[Task], workers: int, address: str | None, bar: "_Progress", on_outcome, log):
    ray = connect(workers, address, log, cpus_per_task=max(task.resources.num_cpus for task in tasks))
    _check_resources(ray, tasks, address, log)
    tracker = _tracker_class(ray).remote()
    call = ray.remote(_call)
    refs, keys = {}, {}
    for task in tasks:
        args = tuple(refs[a.key] if isinstance(a, After) else a for a in task.args)
        options = task.resources.ray_options()
        refs[task.key] = call.options(name=task.key, **options).remote(task.key, task.function, tracker, *args)
        keys[refs[task.key]] = task.key
    outcomes: dict[str, Outcome] = {}
    pending = list(refs.values())
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            starts = ray.get(tracker.snapshot.remote())
            for ref in done:
                key = keys[ref]
                attempts = starts.get(key, {}).get("attempts", 1)
                try:
                    outcomes[key] = _outcome(key, ray.get(ref), attempts)
                except Exception as error:  # noqa: BLE001 - the worker died max_retries + 1 times, or Ray failed
                    outcomes[key] = Outcome(key, False, error=f"{type(error).__name__}: {_first_line(error)}",
                                            attempts=attempts)
                if on_outcome is not None:
                    on_outcome(outcomes[key])
            bar.update(outcomes, running=sum(1 for k in starts if k not in outcomes))
    finally:
        ray.kill(tracker)
    return outcomes


def _first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else repr(error)


class _Progress:
    """Rich bar: tasks finished of total, with done / running / failed counts."""

    def __init__(self, total: int, description: str, enabled: bool):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn(f"[bold]{description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[counts]}"), TimeElapsedColumn(), disable=not enabled)
        self.task = self.progress.add_task(description, total=total, counts=self._counts({}, 0))

    @staticmethod
    def _counts(outcomes: dict[str, Outcome], running: int) -> str:
        failed = sum(not o.ok for o in outcomes.values())
        return f"done {len(outcomes) - failed}  running {running}  failed {failed}"

    def update(self, outcomes: dict[str, Outcome], running: int) -> None:
        self.progress.update(self.task, completed=len(outcomes), counts=self._counts(outcomes, running))

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)
