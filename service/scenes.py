"""`SceneStore`: the scenes sessions run against, each preprocessed once (surface points, floor,
KD-tree) and kept in memory for every session that uses it.

Built in: `simple_room` (the bundled habitat room, Z-up) and `floor` (a flat 8 × 8 m floor at
y = 0, the default for sessions that name no scene when the model needs one). Uploads: glb/gltf/
obj/ply/stl/off meshes or npz point clouds, with the file's up axis and its units (metres per file
unit); broken files are refused with the reader's reason. An npz is refused from its .npy headers
(before any array is read) if it would expand past `max_array_bytes`; point clouds larger than
`n_points` are subsampled to it. Each entry's content hash is computed once, when it is added.
Everything here is blocking work: the routers call it in a worker thread.
"""

from __future__ import annotations

import math
import re
import threading
import uuid
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from model.scene import MESH_SUFFIXES, POINT_SUFFIXES, Scene, UpAxis, load_scene
from service.responses import SceneInfo

ASSETS = Path(__file__).resolve().parents[1] / "assets"
BUILTIN_ROOM = ASSETS / "habitat" / "simple_room.glb"
SUFFIXES = MESH_SUFFIXES + POINT_SUFFIXES
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class SceneTooLarge(ValueError):
    """An upload whose arrays would expand past the limit (413)."""


@dataclass
class SceneEntry:
    id: str
    scene: Scene
    source: str
    up_axis: str
    unit_scale: float
    builtin: bool = False
    path: Path | None = None  # the uploaded file under the scenes folder (removed with the entry)
    sha256: str = field(init=False)

    def __post_init__(self) -> None:
        self.sha256 = self.scene.content_hash()  # once: hashing every point is not free

    def describe(self) -> SceneInfo:
        b = self.scene.bounds
        return SceneInfo(
            id=self.id,
            name=self.scene.name,
            source=self.source,
            up_axis=self.up_axis,
            unit_scale=self.unit_scale,
            points=len(self.scene.points),
            has_mesh=self.scene.mesh is not None,
            floor_height=round(float(self.scene.floor_height), 4),
            bounds=np.round(b, 4).tolist(),
            sha256=self.sha256,
        )


def flat_floor(size_m: float = 8.0, step_m: float = 0.05) -> Scene:
    g = np.arange(-size_m / 2, size_m / 2 + 1e-9, step_m)
    x, z = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    return Scene(points=pts, floor_height=0.0, name="floor")


class SceneStore:
    def __init__(
        self,
        directory: Path,
        *,
        n_points: int = 100_000,
        max_array_bytes: int = 64 * 1024 * 1024,
    ) -> None:
        self.directory = directory
        self.n_points = n_points
        self.max_array_bytes = max_array_bytes
        self._entries: dict[str, SceneEntry] = {}
        self._lock = threading.Lock()

    def builtin(self) -> None:
        """Register the built-in scenes (the room is read once, here)."""
        self._put(SceneEntry("floor", flat_floor(), "builtin", "y", 1.0, builtin=True))
        if BUILTIN_ROOM.is_file():
            room = load_scene(BUILTIN_ROOM, up_axis="z", n_points=self.n_points)
            self._put(SceneEntry("simple_room", room, str(BUILTIN_ROOM), "z", 1.0, builtin=True))

    def _put(self, entry: SceneEntry) -> SceneEntry:
        _ = entry.scene.tree  # build the KD-tree once, before any session needs it
        with self._lock:
            self._entries[entry.id] = entry
        return entry

    def list(self) -> list[SceneEntry]:
        with self._lock:
            return list(self._entries.values())

    def get(self, scene_id: str) -> SceneEntry | None:
        with self._lock:
            return self._entries.get(scene_id)

    def remove(self, scene_id: str) -> SceneEntry:
        """Forget an entry (its memory goes with the last session holding it) and its upload."""
        with self._lock:
            entry = self._entries.pop(scene_id)
        if entry.path is not None:
            entry.path.unlink(missing_ok=True)
        return entry

    def resolve(self, ref: str, up_axis: UpAxis = "y", unit_scale: float = 1.0) -> SceneEntry:
        """A scene id, or a server-side file path (loaded and registered under a new id)."""
        hit = self.get(ref)
        if hit is not None:
            return hit
        path = Path(ref)
        if not is_file_ref(ref) or not path.is_file():
            known = ", ".join(sorted(e.id for e in self.list()))
            raise ValueError(f"scene {ref!r}: neither a scene id ({known}) nor a file")
        return self.add_file(path, up_axis=up_axis, unit_scale=unit_scale, name=path.stem)

    def add_file(
        self,
        path: Path,
        *,
        up_axis: UpAxis,
        unit_scale: float,
        name: str = "",
        uploaded: bool = False,
    ) -> SceneEntry:
        """Load, cap and register a scene file (`uploaded`: ours, deleted with the entry)."""
        if path.suffix.lower() in POINT_SUFFIXES:
            self._check_npz_size(path)
        try:
            scene = load_scene(path, up_axis=up_axis, unit_scale=unit_scale, n_points=self.n_points)
        except (ValueError, FileNotFoundError):
            raise
        except Exception as exc:  # trimesh raises many kinds on broken files
            raise ValueError(
                f"{path.name}: cannot read the scene ({type(exc).__name__}: {exc})"
            ) from None
        scene = _subsample(scene, self.n_points)
        entry = SceneEntry(_new_id(name), scene, path.name, up_axis, unit_scale)
        entry.path = path if uploaded else None
        return self._put(entry)

    def add_upload(
        self, data: bytes, filename: str, *, up_axis: UpAxis, unit_scale: float, name: str = ""
    ) -> SceneEntry:
        """Save an upload and register it; a refused file is removed again."""
        path = self.save_upload(data, filename)
        try:
            return self.add_file(
                path, up_axis=up_axis, unit_scale=unit_scale, name=name, uploaded=True
            )
        except ValueError as exc:
            path.unlink(missing_ok=True)
            public = str(exc).replace(str(path), filename).replace(path.name, filename)
            raise type(exc)(public) from None  # the client's file name, not our path

    def _check_npz_size(self, path: Path) -> None:
        """Refuse an npz whose arrays would expand past the limit, from the .npy headers alone
        (a few hundred compressed bytes can claim gigabytes)."""
        total = sum(_npy_bytes(shape, dtype) for shape, dtype in _npz_headers(path))
        if total > self.max_array_bytes:
            raise SceneTooLarge(
                f"{path.name}: the arrays would expand to {total} bytes, over the limit of "
                f"{self.max_array_bytes} bytes (setting `max_scene_array_bytes`)"
            )

    def save_upload(self, data: bytes, filename: str) -> Path:
        """Write an upload under the scenes directory (our name; only the suffix is kept)."""
        suffix = Path(filename).suffix.lower()
        if suffix not in SUFFIXES:
            raise ValueError(
                f"{filename!r}: unsupported scene format; accepted: {', '.join(SUFFIXES)}"
            )
        if not data:
            raise ValueError(f"{filename!r}: the upload is empty")
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"{uuid.uuid4().hex}{suffix}"
        path.write_bytes(data)
        return path


_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


def is_file_ref(ref: str) -> bool:
    """Whether a scene reference names a file: ids have neither a "/" nor a "."."""
    return "/" in ref or "." in ref


def _npz_headers(path: Path) -> list[tuple[tuple[int, ...], np.dtype]]:
    """(shape, dtype) of each .npy member of an npz, read from the headers only."""
    try:
        with zipfile.ZipFile(path) as zf:
            out = []
            for member in zf.namelist():
                if not member.endswith(".npy"):
                    continue
                with zf.open(member) as fh:
                    version = np.lib.format.read_magic(fh)
                    read = _HEADER_READERS.get(version)
                    if read is None:
                        raise ValueError(f"{member}: unsupported .npy version {version}")
                    shape, _, dtype = read(fh)
                out.append((tuple(shape), dtype))
            return out
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path.name}: cannot read npz: {type(exc).__name__}: {exc}") from None


def _npy_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return math.prod(shape) * max(dtype.itemsize, 1)


def _subsample(scene: Scene, n_points: int) -> Scene:
    """At most `n_points` points (a seeded random subset, in file order); meshes keep theirs."""
    if len(scene.points) <= n_points:
        return scene
    rng = np.random.default_rng(0)
    keep = np.sort(rng.choice(len(scene.points), size=n_points, replace=False))
    normals = None if scene.normals is None else scene.normals[keep]
    return replace(scene, points=scene.points[keep], normals=normals)


def _new_id(name: str) -> str:
    base = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:40] if name else "scene"
    candidate = f"{base}-{uuid.uuid4().hex[:8]}"
    assert _ID.match(candidate)
    return candidate
