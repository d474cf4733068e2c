"""Scenes: a point cloud in world (+Y up, metres) with a KD-tree, its floor height, and optionally
the triangle mesh it was sampled from (for signed distance).

`load_scene` reads meshes (glb/gltf/obj/ply/stl/off via trimesh, area-weighted seeded surface
sampling) and point clouds (ply without faces, npz with `points`). `crop_scene` cuts the model's 2 m
box around the head (docs/model.md, "Streaming sampler") and normalises it like the trackers.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:  # imported where used: cropping (training) needs neither
    import trimesh
    from scipy.spatial import cKDTree

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")
POINT_SUFFIXES = (".npz",)
UpAxis = Literal["y", "z"]

# Crop box (docs/model.md, "Streaming sampler"): ±1 m horizontally around the head, from 2 m
# below it to a little above.
CROP_HALF_WIDTH = 1.0
CROP_BELOW = 2.0
CROP_ABOVE = 0.2
# The reference code united crops around the body every 15 frames (0.5 s) over a window.
CROP_EVERY = 15
# Floor detection: heights are binned this finely; the floor is the lowest bin holding at least
# FLOOR_MIN_SHARE of the upward-facing (or, without normals, of all) points.
FLOOR_BIN = 0.02
FLOOR_MIN_SHARE = 0.05
# Query-point x face pairs per signed-distance chunk (bounds memory to ~100 MB).
SDF_CHUNK = 400_000
SDF_EXACT_MAX_FACES = 5_000


@dataclass
class Scene:
    """points: (P, 3) float32 world; normals: (P, 3) or None; floor_height: metres (world y)."""

    points: np.ndarray
    floor_height: float
    mesh: trimesh.Trimesh | None = None
    normals: np.ndarray | None = None
    name: str = ""
    _tree: cKDTree | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"scene {self.name!r}: points must be a non-empty (P, 3) array")
        if not np.isfinite(pts).all():
            raise ValueError(f"scene {self.name!r}: points contain NaN or inf")
        self.points = pts

    @property
    def tree(self) -> cKDTree:
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def nearest(self, query: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the k nearest scene points to each query point (..., 3)."""
        dist, idx = self.tree.query(np.asarray(query, dtype=np.float64), k=k)
        return np.asarray(dist), np.asarray(idx)

    def signed_distance(self, query: np.ndarray) -> np.ndarray | None:
        """Signed distance (M,) to the mesh, positive inside (as trimesh); None without a mesh.

        Up to SDF_EXACT_MAX_FACES faces: exact, with the sign from the generalised winding number
        (robust to unwelded vertices, as in the habitat room); cost O(M x faces). Larger meshes:
        trimesh's (an rtree for the closest point, ray tests for the sign: needs a closed mesh).
        """
        import trimesh

        if self.mesh is None:
            return None
        q = np.asarray(query, dtype=np.float64).reshape(-1, 3)
        if len(self.mesh.faces) > SDF_EXACT_MAX_FACES:
            return np.asarray(trimesh.proximity.signed_distance(self.mesh, q))
        tri = np.asarray(self.mesh.triangles, dtype=np.float64)
        out = np.empty(len(q))
        step = max(1, SDF_CHUNK // max(1, len(tri)))
        for s in range(0, len(q), step):
            out[s : s + step] = _signed_distance_chunk(tri, q[s : s + step])
        return out

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): min and max corner of the points."""
        return np.stack([self.points.min(axis=0), self.points.max(axis=0)])

    def content_hash(self) -> str:
        """sha256 of the points and floor height (for recordings and caches)."""
        h = hashlib.sha256(self.points.tobytes())
        h.update(np.float64(self.floor_height).tobytes())
        return h.hexdigest()


def _signed_distance_chunk(tri: np.ndarray, q: np.ndarray) -> np.ndarray:
    import trimesh

    m, f = len(q), len(tri)
    pairs_tri = np.broadcast_to(tri[None], (m, f, 3, 3)).reshape(-1, 3, 3)
    pairs_q = np.repeat(q, f, axis=0)
    closest = trimesh.triangles.closest_point(pairs_tri, pairs_q)
    dist = np.linalg.norm(closest - pairs_q, axis=1).reshape(m, f).min(axis=1)
    # Generalised winding number: sum of the triangles' solid angles seen from q, over 4π.
    a, b, c = (tri[None, :, i, :] - q[:, None, :] for i in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    det = np.einsum("mfi,mfi->mf", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("mfi,mfi->mf", a, b) * lc
        + np.einsum("mfi,mfi->mf", b, c) * la
        + np.einsum("mfi,mfi->mf", c, a) * lb
    )
    winding = (2.0 * np.arctan2(det, den)).sum(axis=1) / (4.0 * np.pi)
    return np.where(winding > 0.5, dist, -dist)


def up_axis_matrix(up_axis: UpAxis) -> np.ndarray:
    """Rotation from the file's frame into the +Y-up world (Z-up: −90° about X; docs/protocol.md
    §1)."""
    if up_axis == "y":
        return np.eye(3)
    if up_axis == "z":
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    raise ValueError(f"unknown up_axis {up_axis!r}; expected 'y' or 'z'")


def estimate_floor(points: np.ndarray, normals: np.ndarray | None = None) -> float:
    """Height of the lowest well-populated horizontal layer (upward-facing when normals exist).

    The lowest point is not the floor: a slab's underside or a stray point lies below it.
    """
    y = np.asarray(points, dtype=np.float64)[:, 1]
    if normals is not None:
        up = np.asarray(normals)[:, 1] > 0.9
        if up.sum() > 0:
            y = y[up]
    bins = np.floor((y - y.min()) / FLOOR_BIN).astype(np.int64)
    dense = np.flatnonzero(np.bincount(bins) >= FLOOR_MIN_SHARE * len(y))
    if len(dense) == 0:  # no horizontal layer at all: fall back to a low percentile
        return float(np.percentile(y, 1.0))
    return float(np.median(y[bins == dense[0]]))


def load_scene(
    path: str | Path,
    *,
    up_axis: UpAxis = "y",
    unit_scale: float = 1.0,
    n_points: int = 100_000,
    seed: int = 0,
    floor_height: float | None = None,
) -> Scene:
    """Read a mesh or point cloud into a world-frame Scene.

    up_axis: the file's up axis; unit_scale: metres per file unit; n_points: surface samples for
    meshes (point clouds keep their points); floor_height: override the detected floor (world y).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such scene file")
    if unit_scale <= 0 or not np.isfinite(unit_scale):
        raise ValueError(f"{path}: unit_scale must be a positive number, got {unit_scale}")
    if n_points <= 0:
        raise ValueError(f"{path}: n_points must be positive, got {n_points}")
    suffix = path.suffix.lower()
    rot = up_axis_matrix(up_axis)
    mesh: trimesh.Trimesh | None = None
    normals: np.ndarray | None = None
    if suffix in POINT_SUFFIXES:
        points = _read_npz_points(path)
    elif suffix in MESH_SUFFIXES:
        geom = _read_geometry(path)
        if isinstance(geom, trimesh.Trimesh):
            mesh = geom.copy()
            mesh.apply_transform(_affine(rot, unit_scale))
            points, normals = _sample_surface(mesh, n_points, seed, path)
        else:
            points = np.asarray(geom.vertices, dtype=np.float64)
    else:
        accepted = ", ".join(MESH_SUFFIXES + POINT_SUFFIXES)
        raise ValueError(f"{path}: unknown scene format {suffix!r}; accepted: {accepted}")
    if mesh is None:
        if len(points) == 0:
            raise ValueError(f"{path}: the point cloud is empty")
        if not np.isfinite(points).all():
            raise ValueError(f"{path}: the point cloud contains NaN or inf")
        points = (points @ rot.T) * unit_scale
    floor = estimate_floor(points, normals) if floor_height is None else float(floor_height)
    return Scene(points=points, floor_height=floor, mesh=mesh, normals=normals, name=path.name)


def _affine(rot: np.ndarray, scale: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot * scale
    return m


def _read_npz_points(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as z:
            files = list(z.files)
            pts = np.asarray(z["points"], dtype=np.float64) if "points" in files else None
    except Exception as exc:  # not a zip, corrupt member, pickled data: all "cannot read"
        raise ValueError(f"{path}: cannot read npz: {type(exc).__name__}: {exc}") from exc
    if pts is None:
        raise ValueError(f"{path}: npz scene needs key 'points' (P, 3); has {files}")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{path}: key 'points' must be (P, 3), got {pts.shape}")
    return pts


def _read_geometry(path: Path) -> trimesh.Trimesh | trimesh.PointCloud:
    """One Trimesh (scene graphs flattened with their transforms) or a PointCloud."""
    import trimesh

    try:
        loaded = trimesh.load(path, force=None, process=False)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise ValueError(f"{path}: cannot read mesh: {type(exc).__name__}: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):
        if not loaded.geometry:
            raise ValueError(f"{path}: the mesh file holds no geometry")
        loaded = loaded.to_geometry()
    if isinstance(loaded, trimesh.Trimesh):
        if len(loaded.faces) == 0:
            if len(loaded.vertices) == 0:
                raise ValueError(f"{path}: the mesh is empty (no faces, no vertices)")
            return trimesh.PointCloud(loaded.vertices)
        if not np.isfinite(loaded.vertices).all():
            raise ValueError(f"{path}: mesh vertices contain NaN or inf")
        return loaded
    if isinstance(loaded, trimesh.PointCloud):
        return loaded
    raise ValueError(f"{path}: unsupported geometry {type(loaded).__name__} (need faces or points)")


def _sample_surface(
    mesh: trimesh.Trimesh, n_points: int, seed: int, path: Path
) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if not mesh.area > 0:
        raise ValueError(f"{path}: the mesh has zero surface area")
    points, face_idx = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    return np.asarray(points), np.asarray(mesh.face_normals[face_idx])


def crop_box_mask(
    points: np.ndarray,
    head: np.ndarray,
    half_width: float = CROP_HALF_WIDTH,
    below: float = CROP_BELOW,
    above: float = CROP_ABOVE,
) -> np.ndarray:
    """Points inside the crop box around one head position (3,)."""
    d = points - head
    return (
        (np.abs(d[:, 0]) <= half_width)
        & (np.abs(d[:, 2]) <= half_width)
        & (d[:, 1] >= -below)
        & (d[:, 1] <= above)
    )


def crop_scene(
    points: np.ndarray,
    head_pos: np.ndarray,
    n_points: int,
    rng: np.random.Generator | None = None,
    *,
    origin: np.ndarray | None = None,
    every: int = CROP_EVERY,
    half_width: float = CROP_HALF_WIDTH,
    below: float = CROP_BELOW,
    above: float = CROP_ABOVE,
) -> np.ndarray:
    """The scene points around the head, in the window frame, exactly n_points of them.

    head_pos: (3,) or (T, 3) world head positions; with a trajectory, the boxes around every
    `every`-th frame (and the last) are united, so a walking body keeps its floor. origin: the
    window origin to subtract (default: the first head position's horizontal x, z with y = 0, as
    the trackers are normalised). More points than n_points: a random subset; fewer: repeated at
    random; none in the box (head far from the scene): the n_points nearest to the first head.
    Box sizes: see SceneConfig (half_width, below, above). Returns float32 (n_points, 3).
    """
    pts = np.asarray(points, dtype=np.float32)
    heads = np.asarray(head_pos, dtype=np.float32).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("crop_scene: the scene has no points")
    rng = np.random.default_rng(0) if rng is None else rng
    if origin is None:
        origin = np.array([heads[0, 0], 0.0, heads[0, 2]], dtype=np.float32)
    picks = heads[sorted({*range(0, len(heads), max(1, every)), len(heads) - 1})]
    # One pass for the union's bounding box, then the exact boxes on that subset only.
    lo = picks.min(axis=0) - np.array([half_width, below, half_width])
    hi = picks.max(axis=0) + np.array([half_width, above, half_width])
    cand = np.flatnonzero(((pts >= lo) & (pts <= hi)).all(axis=1))
    inside = np.zeros(len(cand), dtype=bool)
    for head in picks:
        inside |= crop_box_mask(pts[cand], head, half_width, below, above)
    idx = cand[inside]
    if len(idx) == 0:
        dist = np.linalg.norm(pts - heads[0], axis=1)
        idx = np.argsort(dist)[:n_points]
    if len(idx) >= n_points:
        chosen = rng.choice(idx, size=n_points, replace=False)
    else:
        chosen = np.concatenate([idx, rng.choice(idx, size=n_points - len(idx), replace=True)])
    return (pts[chosen] - np.asarray(origin, dtype=np.float32)).astype(np.float32)
