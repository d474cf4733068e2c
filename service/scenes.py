"""`SceneStore`: the scenes sessions run against, each preprocessed once (surface points, floor,
KD-tree) and kept in memory for every session that uses it.

Built in: `simple_room` (the bundled habitat room, Z-up) and `floor` (a flat 8 × 8 m floor at
y = 0, the default for sessions that name no scene when the model needs one). Uploads: glb/gltf/
obj/ply/stl/off meshes or npz point clouds, with the file's up axis and its units (metres per file
unit); broken files are refused with the reader's reason.
"""

from __future__ import annotations

import re
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.scene import MESH_SUFFIXES, POINT_SUFFIXES, Scene, UpAxis, load_scene

ASSETS = Path(__file__).resolve().parents[1] / "assets"
BUILTIN_ROOM = ASSETS / "habitat" / "simple_room.glb"
SUFFIXES = MESH_SUFFIXES + POINT_SUFFIXES
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass
class SceneEntry:
    id: str
    scene: Scene
    source: str
    up_axis: str
    unit_scale: float

    def describe(self) -> dict[str, Any]:
        b = self.scene.bounds
        return {
            "id": self.id,
            "name": self.scene.name,
            "source": self.source,
            "up_axis": self.up_axis,
            "unit_scale": self.unit_scale,
            "points": len(self.scene.points),
            "has_mesh": self.scene.mesh is not None,
            "floor_height": round(float(self.scene.floor_height), 4),
            "bounds": np.round(b, 4).tolist(),
            "sha256": self.scene.content_hash(),
        }


def flat_floor(size_m: float = 8.0, step_m: float = 0.05) -> Scene:
    g = np.arange(-size_m / 2, size_m / 2 + 1e-9, step_m)
    x, z = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    return Scene(points=pts, floor_height=0.0, name="floor")


class SceneStore:
    def __init__(self, directory: Path, *, n_points: int = 100_000) -> None:
        self.directory = directory
        self.n_points = n_points
        self._entries: dict[str, SceneEntry] = {}
        self._lock = threading.Lock()

    def builtin(self) -> None:
        """Register the built-in scenes (the room is read once, here)."""
        self._put(SceneEntry("floor", flat_floor(), "builtin", "y", 1.0))
        if BUILTIN_ROOM.is_file():
            room = load_scene(BUILTIN_ROOM, up_axis="z", n_points=self.n_points)
            self._put(SceneEntry("simple_room", room, str(BUILTIN_ROOM), "z", 1.0))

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

    def resolve(self, ref: str, up_axis: UpAxis = "y", unit_scale: float = 1.0) -> SceneEntry:
        """A scene id, or a server-side file path (loaded and registered under a new id)."""
        hit = self.get(ref)
        if hit is not None:
            return hit
        path = Path(ref)
        if not path.is_file():
            known = ", ".join(sorted(e.id for e in self.list()))
            raise ValueError(f"scene {ref!r}: neither a scene id ({known}) nor a file")
        return self.add_file(path, up_axis=up_axis, unit_scale=unit_scale, name=path.stem)

    def add_file(
        self, path: Path, *, up_axis: UpAxis, unit_scale: float, name: str = ""
    ) -> SceneEntry:
        try:
            scene = load_scene(path, up_axis=up_axis, unit_scale=unit_scale, n_points=self.n_points)
        except (ValueError, FileNotFoundError):
            raise
        except Exception as exc:  # trimesh raises many kinds on broken files
            raise ValueError(
                f"{path.name}: cannot read the scene ({type(exc).__name__}: {exc})"
            ) from None
        scene_id = _new_id(name)
        return self._put(SceneEntry(scene_id, scene, path.name, up_axis, unit_scale))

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


def _new_id(name: str) -> str:
    base = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:40] if name else "scene"
    candidate = f"{base}-{uuid.uuid4().hex[:8]}"
    assert _ID.match(candidate)
    return candidate
