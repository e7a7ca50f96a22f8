"""On-disk object library: one checksummed, versioned directory per object.

Layout of a library root::

    <root>/<name>/entry.json     metadata (format tag and version, name, category, model spec, voxel
                                 size, FPFH radius, keyframe intrinsics, descriptor kind, provenance,
                                 array manifest, checksums)
    <root>/<name>/arrays.npz     every array (model parameters, box, cloud, normals, FPFH,
                                 keyframe poses, descriptor), written with allow_pickle off

An entry is written into a hidden temporary directory beside its final place and renamed into place
in one step, so a reader never sees half an entry and a killed writer leaves only a hidden
`.tmp-*` directory that `names()` ignores (and the next writer removes). Writers hold the library's
lock (`Library.writing`: `engine.file_lock` on `<root>/.lock`, which names the holder's PID), so
the existence check and the rename of `add` are one step: of two processes adding one name, one
adds it and the other is told it exists. Readers take no lock. `entry.json` carries the sha256 of
`arrays.npz` and of its own canonical JSON (sorted keys, no spaces, without the checksum block);
both are verified on every load. Floats in JSON are written with Python's shortest round-trip repr, so a loaded entry
is bit-identical to the saved one.

Object frame: every geometric array of an entry is in the entry's own object frame (whatever frame
the model was fitted in: a mesh's frame, or a previous run's object frame). A registration gives
T_world_object; `LibraryEntry.world_to_cube(T_world_object)` is then the 3x4 map the mapper stores.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import importlib.metadata
import io
import json
import os
import re
import shutil
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Iterable

import numpy as np

from engine import file_lock
from kernels.common.atomic_io import check_free_space, folder_mode
from kernels.common.camera import Intrinsics, check_rigid
from kernels.spec import ModelSpec

FORMAT = "priormap-library-entry"
FORMAT_VERSION = 1
"""Bump when the layout of entry.json / arrays.npz changes; entries of other versions are refused."""
ENTRY_FILE = "entry.json"
ARRAYS_FILE = "arrays.npz"
PARAMETER_GROUPS = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color")
FPFH_DIMENSION = 33
_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
LOCK_FILE = ".lock"
LOCK_WAIT_S = 60.0
"""How long a writer waits for another writer's lock (seconds); an add holds it for one entry's write."""
_LEFTOVER_PREFIXES = (".tmp-", ".trash-")


class LibraryError(RuntimeError):
    """A library entry is missing, corrupt, of another format version, or incompatible."""


class LibraryLocked(LibraryError):
    """Another process holds the library's writer lock (the message names its PID)."""


class LibraryWarning(UserWarning):
    """A corrupt entry was skipped while loading a whole library."""


def priormap_version() -> str:
    """Installed priormap version, or 'unknown' when running from a source tree that is not installed."""
    try:
        return importlib.metadata.version("priormap")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclasses.dataclass(frozen=True)
class Provenance:
    """Where an entry's model came from."""

    source: str
    """'mesh' (fitted to renders of a 3D mesh) or 'run' (an object of a previous mapping run)."""
    mesh_path: str | None = None
    """Path of the source mesh (source 'mesh')."""
    run_folder: str | None = None
    """Output folder of the source run (source 'run')."""
    instance_id: int | None = None
    """Instance id of the object in that run (source 'run')."""
    created_utc: str = dataclasses.field(default_factory=_utc_now)
    """Creation time, ISO 8601 UTC (YYYY-MM-DDTHH:MM:SSZ)."""
    priormap_version: str = dataclasses.field(default_factory=priormap_version)
    """priormap version that wrote the entry."""

    def __post_init__(self) -> None:
        if self.source == "mesh":
            if not self.mesh_path:
                raise ValueError("provenance 'mesh' needs mesh_path")
        elif self.source == "run":
            if not self.run_folder or self.instance_id is None:
                raise ValueError("provenance 'run' needs run_folder and instance_id")
            object.__setattr__(self, "instance_id", int(self.instance_id))
        else:
            raise ValueError(f"provenance source must be 'mesh' or 'run', got {self.source!r}")

    @classmethod
    def from_mesh(cls, mesh_path: str | os.PathLike) -> "Provenance":
        return cls(source="mesh", mesh_path=str(mesh_path))

    @classmethod
    def from_run(cls, run_folder: str | os.PathLike, instance_id: int) -> "Provenance":
        return cls(source="run", run_folder=str(run_folder), instance_id=int(instance_id))

    def describe(self) -> str:
        return self.mesh_path if self.source == "mesh" else f"{self.run_folder}#{self.instance_id}"


def _float_array(value, what: str, shape: tuple | None = None, ndim: int | None = None) -> np.ndarray:
    array = np.asarray(value)
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{what} must be a float array, got dtype {array.dtype}")
    if shape is not None and array.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {array.shape}")
    if ndim is not None and array.ndim != ndim:
        raise ValueError(f"{what} must be {ndim}-D, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what} contains NaN or inf")
    return array


def spec_to_json(spec: ModelSpec) -> dict:
    return {key: list(value) if isinstance(value, tuple) else value
            for key, value in dataclasses.asdict(spec).items()}


def spec_from_json(data: dict) -> ModelSpec:
    known = {field.name for field in dataclasses.fields(ModelSpec)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"model spec has unknown fields {unknown}")
    return ModelSpec(**{key: tuple(value) if isinstance(value, list) else value for key, value in data.items()})


@dataclasses.dataclass
class ModelParameters:
    """One object model in its object frame: the four parameter groups and the object -> cube map."""

    spec: ModelSpec
    """Sizes the parameters were laid out with (kernels/spec.py)."""
    grid_shape: np.ndarray
    """[G] shape (occupancy) feature grid."""
    grid_color: np.ndarray
    """[G] colour feature grid."""
    mlp_geometry: np.ndarray
    """[Pg] flat geometry MLP."""
    mlp_color: np.ndarray
    """[Pc] flat colour MLP."""
    object_to_cube: np.ndarray
    """[3, 4] float64 map [A | b] of the object frame to the unit grid cube (x_cube = A x_obj + b)."""

    def __post_init__(self) -> None:
        sizes = {"grid_shape": self.spec.grid_size, "grid_color": self.spec.grid_size,
                 "mlp_geometry": self.spec.geometry_mlp_size, "mlp_color": self.spec.color_mlp_size}
        for group, size in sizes.items():
            setattr(self, group, _float_array(getattr(self, group), f"model {group}", shape=(size,)))
        self.object_to_cube = _float_array(self.object_to_cube, "model object_to_cube", shape=(3, 4))
        if abs(np.linalg.det(self.object_to_cube[:, :3])) < 1e-12:
            raise ValueError("model object_to_cube: the 3x3 part is singular")

    @classmethod
    def from_object(cls, values: dict, spec: ModelSpec, object_to_cube: np.ndarray | None = None) -> "ModelParameters":
        """From an `ObjectModels.get_object(slot)` dict; its world_to_cube is the object frame's map
        unless `object_to_cube` is given (e.g. after re-expressing a run's object in a new frame)."""
        transform = values["world_to_cube"] if object_to_cube is None else object_to_cube
        return cls(spec=spec, object_to_cube=np.asarray(transform, np.float64),
                   **{group: np.array(values[group]) for group in PARAMETER_GROUPS})

    def object_values(self, world_to_cube: np.ndarray) -> dict[str, np.ndarray]:
        """A dict for `ObjectModels.set_object`: the parameters with the given world -> cube map
        (fresh optimiser state)."""
        values = {group: getattr(self, group) for group in PARAMETER_GROUPS}
        values["world_to_cube"] = np.asarray(world_to_cube, np.float64)
        return values

    def check_compatible(self, spec: ModelSpec, where: str = "library entry") -> None:
        """LibraryError unless parameters laid out with `self.spec` can be loaded into models of `spec`."""
        for name in ("resolutions", "geometry_widths", "color_widths"):
            mine, theirs = getattr(self.spec, name), getattr(spec, name)
            if tuple(mine) != tuple(theirs):
                raise LibraryError(f"{where}: model {name} {list(mine)} do not match the mapper's {list(theirs)}")


@dataclasses.dataclass
class LibraryEntry:
    """Everything stored for one object; every geometric array is in the entry's object frame."""

    name: str
    """Directory name: letters, digits, '_', '.', '-' (first character a letter or digit)."""
    category: str
    """Semantic category (retrieval only compares entries of the query's category)."""
    model: ModelParameters
    """Shape and colour grids and MLPs with the object -> cube map."""
    box_lower: np.ndarray
    """[3] object box minimum, object frame, metres."""
    box_upper: np.ndarray
    """[3] object box maximum, object frame, metres."""
    points: np.ndarray
    """[N, 3] coarse surface cloud (one point per voxel of `voxel_size`), object frame, metres."""
    normals: np.ndarray
    """[N, 3] unit outward normals of `points`."""
    voxel_size: float
    """Voxel size (metres) the cloud was downsampled with and its FPFH features computed at;
    registration downsamples the current view with the same size."""
    fpfh: np.ndarray
    """[33, N] FPFH features of `points` (open3d layout)."""
    fpfh_radius: float
    """Neighbourhood radius (metres) the FPFH features were computed with; registration describes
    the current view with the same radius."""
    keyframe_poses: np.ndarray
    """[M, 4, 4] camera -> object poses T_object_camera of the stored keyframes (OpenCV axes)."""
    keyframe_intrinsics: tuple[Intrinsics, ...]
    """Intrinsics of each stored keyframe (M entries)."""
    descriptor: np.ndarray
    """[D] unit retrieval descriptor (mean of the descriptors of several views, renormalised)."""
    descriptor_kind: str
    """Which descriptor (engine.library.descriptor.descriptor_kind): only equal kinds are compared."""
    provenance: Provenance
    """Source mesh or run and instance, creation time, priormap version."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_PATTERN.match(self.name):
            raise ValueError(f"library entry name {self.name!r} must match {_NAME_PATTERN.pattern}")
        where = f"library entry {self.name!r}"
        if not isinstance(self.category, str) or not self.category:
            raise ValueError(f"{where}: category must be a non-empty string")
        self.box_lower = _float_array(self.box_lower, f"{where} box_lower", shape=(3,))
        self.box_upper = _float_array(self.box_upper, f"{where} box_upper", shape=(3,))
        if not np.all(self.box_upper > self.box_lower):
            raise ValueError(f"{where}: box_upper {self.box_upper} must exceed box_lower {self.box_lower}")
        self.points = _float_array(self.points, f"{where} points", ndim=2)
        count = len(self.points)
        if self.points.shape != (count, 3) or count < 3:
            raise ValueError(f"{where}: points must be [N >= 3, 3], got {self.points.shape}")
        self.normals = _float_array(self.normals, f"{where} normals", shape=(count, 3))
        self.fpfh = _float_array(self.fpfh, f"{where} fpfh", shape=(FPFH_DIMENSION, count))
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"{where}: voxel_size must be positive metres, got {self.voxel_size!r}")
        self.voxel_size = float(self.voxel_size)
        if not (np.isfinite(self.fpfh_radius) and self.fpfh_radius > 0):
            raise ValueError(f"{where}: fpfh_radius must be positive metres, got {self.fpfh_radius!r}")
        self.fpfh_radius = float(self.fpfh_radius)
        self.keyframe_poses = _float_array(self.keyframe_poses, f"{where} keyframe_poses", ndim=3)
        if self.keyframe_poses.shape[1:] != (4, 4):
            raise ValueError(f"{where}: keyframe_poses must be [M, 4, 4], got {self.keyframe_poses.shape}")
        for index, pose in enumerate(self.keyframe_poses):
            check_rigid(pose, f"{where} keyframe_poses[{index}]")
        self.keyframe_intrinsics = tuple(self.keyframe_intrinsics)
        if len(self.keyframe_intrinsics) != len(self.keyframe_poses) or not all(
                isinstance(k, Intrinsics) and k.width is not None for k in self.keyframe_intrinsics):
            raise ValueError(f"{where}: need one Intrinsics with its image size per keyframe pose "
                             f"({len(self.keyframe_poses)}), got {len(self.keyframe_intrinsics)}")
        self.descriptor = _float_array(self.descriptor, f"{where} descriptor", ndim=1)
        if self.descriptor.size == 0 or not np.any(self.descriptor):
            raise ValueError(f"{where}: descriptor is empty or all zero")
        if not isinstance(self.descriptor_kind, str) or not self.descriptor_kind:
            raise ValueError(f"{where}: descriptor_kind must be a non-empty string")
        if not isinstance(self.model, ModelParameters) or not isinstance(self.provenance, Provenance):
            raise ValueError(f"{where}: model must be ModelParameters and provenance Provenance")

    @property
    def extent(self) -> np.ndarray:
        """[3] box size, metres."""
        return self.box_upper - self.box_lower

    def world_to_cube(self, T_world_object: np.ndarray) -> np.ndarray:
        """3x4 world -> cube map of this model placed at T_world_object (object -> world, rigid)."""
        T_object_world = np.linalg.inv(check_rigid(T_world_object, f"T_world_object of {self.name!r}"))
        A, b = self.model.object_to_cube[:, :3], self.model.object_to_cube[:, 3]
        out = np.zeros((3, 4))
        out[:, :3] = A @ T_object_world[:3, :3]
        out[:, 3] = A @ T_object_world[:3, 3] + b
        return out

    # ------------------------------------------------------------------ serialisation
    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {group: getattr(self.model, group) for group in PARAMETER_GROUPS}
        arrays.update(object_to_cube=self.model.object_to_cube, box_lower=self.box_lower, box_upper=self.box_upper,
                      points=self.points, normals=self.normals, fpfh=self.fpfh,
                      keyframe_poses=self.keyframe_poses, descriptor=self.descriptor)
        return {key: np.ascontiguousarray(value) for key, value in arrays.items()}

    def _metadata(self, arrays: dict[str, np.ndarray]) -> dict:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "category": self.category,
            "spec": spec_to_json(self.model.spec),
            "voxel_size": self.voxel_size,
            "fpfh_radius": self.fpfh_radius,
            "keyframe_intrinsics": [dataclasses.asdict(k) for k in self.keyframe_intrinsics],
            "descriptor_kind": self.descriptor_kind,
            "provenance": dataclasses.asdict(self.provenance),
            "arrays": {key: {"dtype": value.dtype.str, "shape": list(value.shape)} for key, value in arrays.items()},
        }


def canonical_json(data: dict) -> bytes:
    """The bytes the metadata checksum is taken of: sorted keys, no whitespace, UTF-8."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def encode_entry(entry: LibraryEntry) -> tuple[bytes, bytes]:
    """(entry.json bytes, arrays.npz bytes) of an entry, checksums included."""
    arrays = entry._arrays()
    array_bytes = _npz_bytes(arrays)
    metadata = entry._metadata(arrays)
    metadata["checksums"] = {"arrays_sha256": _sha256(array_bytes),
                             "metadata_sha256": _sha256(canonical_json(metadata))}
    return (json.dumps(metadata, indent=2, sort_keys=True) + "\n").encode("utf-8"), array_bytes


def decode_entry(directory: Path) -> LibraryEntry:
    """Read and verify one entry directory; any problem is a LibraryError naming the path."""
    return _decode(*_read_verified(Path(directory)))


def _read_verified(directory: Path) -> tuple[Path, dict, bytes]:
    """(directory, metadata without checksums, arrays bytes) after the format, version and checksum checks."""
    meta_path, arrays_path = directory / ENTRY_FILE, directory / ARRAYS_FILE
    try:
        metadata = json.loads(meta_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LibraryError(f"{meta_path}: missing (not a library entry)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise LibraryError(f"{meta_path}: unreadable metadata ({error})") from None
    if not isinstance(metadata, dict):
        raise LibraryError(f"{meta_path}: not a JSON object")
    if metadata.get("format") != FORMAT:
        raise LibraryError(f"{meta_path}: not a priormap library entry (format tag {metadata.get('format')!r})")
    version = metadata.get("format_version")
    if version != FORMAT_VERSION:
        raise LibraryError(f"{meta_path}: entry format version {version!r}, this priormap reads version "
                           f"{FORMAT_VERSION}; rebuild the entry (tools/build_library.py)")
    checksums = metadata.pop("checksums", None)
    if not isinstance(checksums, dict):
        raise LibraryError(f"{meta_path}: no checksums block")
    if _sha256(canonical_json(metadata)) != checksums.get("metadata_sha256"):
        raise LibraryError(f"{meta_path}: metadata checksum mismatch (edited or corrupt)")
    try:
        array_bytes = arrays_path.read_bytes()
    except OSError as error:
        raise LibraryError(f"{arrays_path}: unreadable ({error})") from None
    if _sha256(array_bytes) != checksums.get("arrays_sha256"):
        raise LibraryError(f"{arrays_path}: checksum mismatch (corrupt or replaced)")
    return directory, metadata, array_bytes


def _decode(directory: Path, metadata: dict, array_bytes: bytes) -> LibraryEntry:
    arrays_path = directory / ARRAYS_FILE
    try:
        with np.load(io.BytesIO(array_bytes), allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except Exception as error:  # noqa: BLE001 - any decoding failure is one corrupt-entry error
        raise LibraryError(f"{arrays_path}: cannot decode ({error})") from None
    manifest = metadata.get("arrays", {})
    for key, description in manifest.items():
        array = arrays.get(key)
        if array is None or array.dtype.str != description["dtype"] or list(array.shape) != description["shape"]:
            raise LibraryError(f"{arrays_path}: array {key!r} does not match the manifest {description}")
    if set(arrays) != set(manifest):
        raise LibraryError(f"{arrays_path}: arrays {sorted(arrays)} differ from the manifest {sorted(manifest)}")
    try:
        return _entry_from(metadata, arrays)
    except (KeyError, TypeError, ValueError) as error:
        raise LibraryError(f"{directory}: invalid entry ({error})") from None


def _entry_from(metadata: dict, arrays: dict[str, np.ndarray]) -> LibraryEntry:
    model = ModelParameters(spec=spec_from_json(metadata["spec"]), object_to_cube=arrays["object_to_cube"],
                            **{group: arrays[group] for group in PARAMETER_GROUPS})
    return LibraryEntry(
        name=metadata["name"], category=metadata["category"], model=model,
        box_lower=arrays["box_lower"], box_upper=arrays["box_upper"], points=arrays["points"],
        normals=arrays["normals"], voxel_size=metadata["voxel_size"], fpfh=arrays["fpfh"],
        fpfh_radius=metadata["fpfh_radius"],
        keyframe_poses=arrays["keyframe_poses"],
        keyframe_intrinsics=tuple(Intrinsics(**k) for k in metadata["keyframe_intrinsics"]),
        descriptor=arrays["descriptor"], descriptor_kind=metadata["descriptor_kind"],
        provenance=Provenance(**metadata["provenance"]),
    )


class Library:
    """A directory of entries. Decoded entries are cached (keyed by checksums); treat them as read-only."""

    def __init__(self, root: str | os.PathLike, create: bool = True):
        self.root = Path(root)
        if create:
            self.root.mkdir(parents=True, exist_ok=True)
        elif not self.root.is_dir():
            raise LibraryError(f"{self.root}: library directory does not exist")
        self._cache: dict[str, tuple[tuple, LibraryEntry]] = {}
        self._thread_lock = threading.RLock()
        self._lock_depth = 0

    def path(self, name: str) -> Path:
        if not isinstance(name, str) or not _NAME_PATTERN.match(name):
            raise LibraryError(f"{self.root}: invalid entry name {name!r}")
        return self.root / name

    def names(self) -> list[str]:
        """Sorted entry directory names (hidden temporary directories excluded)."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and _NAME_PATTERN.match(p.name))

    def __contains__(self, name: str) -> bool:
        return name in self.names()

    def __len__(self) -> int:
        return len(self.names())

    @contextlib.contextmanager
    def writing(self, wait_s: float = LOCK_WAIT_S):
        """Hold the library's writer lock: at most one writer per library, across processes and hosts
        sharing the folder (flock; on NFS the kernel maps it to a POSIX lock). Re-entrant within this
        object; other threads using this object wait for it. After `wait_s` seconds of another
        writer holding it, LibraryLocked names that writer's PID, host and start time."""
        with self._thread_lock:
            if self._lock_depth:
                self._lock_depth += 1
                try:
                    yield
                finally:
                    self._lock_depth -= 1
                return
            try:
                with file_lock.exclusive(self.root / LOCK_FILE, wait_s, f"library {self.root}"):
                    self._lock_depth = 1
                    try:
                        self._remove_leftovers()
                        yield
                    finally:
                        self._lock_depth = 0
            except file_lock.LockHeld as error:
                raise LibraryLocked(str(error)) from None
            except file_lock.LockUnavailable as error:
                raise LibraryError(str(error)) from None

    def _remove_leftovers(self) -> None:
        """Staging and trash folders of writers that were killed (only a lock holder makes them)."""
        for path in self.root.iterdir():
            if path.is_dir() and path.name.startswith(_LEFTOVER_PREFIXES):
                shutil.rmtree(path, ignore_errors=True)

    def add(self, entry: LibraryEntry, overwrite: bool = False) -> Path:
        """Write `entry` atomically as <root>/<entry.name> under the library's lock; an existing entry is an
        error unless overwrite (then it is replaced in one rename: readers see the old or the new entry)."""
        target = self.path(entry.name)
        meta_bytes, array_bytes = encode_entry(entry)
        with self.writing():
            if target.exists() and not overwrite:
                raise LibraryError(f"{target}: entry exists (pass overwrite=True to replace it)")
            staging = trash = None
            try:
                check_free_space(target, len(array_bytes) + len(meta_bytes), f"library entry {entry.name!r}")
                staging = Path(tempfile.mkdtemp(prefix=f".tmp-{entry.name}-", dir=self.root))
                os.chmod(staging, folder_mode())  # mkdtemp's 0700 would hide the entry from the group
                _write_file(staging / ARRAYS_FILE, array_bytes)
                _write_file(staging / ENTRY_FILE, meta_bytes)
                if target.exists():
                    trash = self._trash_path(entry.name)
                    os.rename(target, trash)
                os.rename(staging, target)
            except OSError as error:
                if trash is not None and trash.exists() and not target.exists():
                    os.rename(trash, target)  # put the old entry back: nothing was replaced
                    trash = None
                raise LibraryError(f"{target}: cannot write the entry ({error.strerror or error})") from None
            finally:
                for leftover in (staging, trash):
                    if leftover is not None and leftover.exists():
                        shutil.rmtree(leftover, ignore_errors=True)
        self._cache.pop(entry.name, None)
        return target

    def _trash_path(self, name: str) -> Path:
        return self.root / f".trash-{name}-{os.getpid()}-{time.monotonic_ns()}"

    def remove(self, name: str) -> None:
        target = self.path(name)
        with self.writing():
            if not target.is_dir():
                raise LibraryError(f"{target}: no such library entry")
            trash = self._trash_path(name)
            try:
                os.rename(target, trash)  # the name is free at once even if the delete is interrupted
            except OSError as error:
                raise LibraryError(f"{target}: cannot remove the entry ({error.strerror or error})") from None
            shutil.rmtree(trash, ignore_errors=True)
        self._cache.pop(name, None)

    def get(self, name: str) -> LibraryEntry:
        """The verified entry called `name`; LibraryError if it is missing, corrupt or of another version.

        Both files are re-read and their checksums verified on every call; only decoding is cached
        (keyed by the checksums), so an entry changed on disk is never served stale.
        """
        directory = self.path(name)
        if not directory.is_dir():
            raise LibraryError(f"{directory}: no such library entry (known: {self.names()})")
        _, metadata, array_bytes = _read_verified(directory)
        key = (_sha256(canonical_json(metadata)), _sha256(array_bytes))
        cached = self._cache.get(name)
        if cached is not None and cached[0] == key:
            return cached[1]
        entry = _decode(directory, metadata, array_bytes)
        if entry.name != name:
            raise LibraryError(f"{directory}: entry.json names the entry {entry.name!r}, not its directory {name!r}")
        self._cache[name] = (key, entry)
        return entry

    def load_all(self) -> list[LibraryEntry]:
        """Every readable entry; corrupt ones are skipped with a LibraryWarning naming their path."""
        entries = []
        for name in self.names():
            try:
                entries.append(self.get(name))
            except LibraryError as error:
                warnings.warn(f"skipping library entry {self.root / name}: {error}", LibraryWarning, stacklevel=2)
        return entries

    def entries(self, category: str | None = None) -> list[LibraryEntry]:
        """load_all(), restricted to one category when given."""
        return [entry for entry in self.load_all() if category is None or entry.category == category]

    def verify(self) -> list[tuple[str, str]]:
        """(name, problem) of every entry that fails to load, decoding every entry afresh."""
        problems = []
        for name in self.names():
            self._cache.pop(name, None)
            try:
                self.get(name)
            except LibraryError as error:
                problems.append((name, str(error)))
        return problems


def as_entries(library: "Library | Iterable[LibraryEntry]") -> list[LibraryEntry]:
    """Entries of a Library (corrupt ones skipped with a warning) or of any iterable of entries."""
    return library.load_all() if isinstance(library, Library) else list(library)
