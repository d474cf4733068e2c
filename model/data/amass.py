"""AMASS `.npz` reader (SMPL-H layout) → `MocapClip` on the SMPL-22 body, converted to +Y up.

Only the first 22 joints are used (root + 21 body joints; hands dropped). The rest skeleton is the
vendored SMPL-H male body (betas = 0) for `male` and `female` files and the SMPL neutral body for
`neutral`: betas are recorded in meta but not applied (we have rest joints, not the shape model).

SMPL's `trans` excludes the pelvis rest offset and the root rotation pivots about the pelvis, so
the pelvis in AMASS's Z-up world is `trans + J0`. The whole result is then rotated −90° about X
(Z-up → Y-up), positions and global rotations alike. An AMASS body standing upright therefore has a
root orientation of about +90° about X in the file and about identity (plus heading) here.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from model import rotations_np as rot
from model.data.bvh import clip_name
from model.data.mocap import MocapClip
from model.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, forward_kinematics_np, load_body

# −90° about X: (x, y, z) → (x, z, −y), so AMASS's +Z up becomes +Y up.
ZUP_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_FPS_KEYS = ("mocap_framerate", "mocap_frame_rate")


def _load(path: Path) -> dict[str, np.ndarray]:
    try:
        npz = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable npz archive: {exc}") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an npz archive (a single array); AMASS files are .npz")
    out = {}
    with npz:
        for key in npz.files:
            try:
                out[key] = npz[key]
            except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
                raise ValueError(f"{path}: key {key!r} cannot be read: {exc}") from None
    return out


def _require(data: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in data:
        raise ValueError(f"{path}: missing key {key!r} (AMASS needs poses, trans, mocap_framerate)")
    return data[key]


def _finite(array: np.ndarray, key: str, path: Path) -> np.ndarray:
    try:
        out = np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: key {key!r} is not numeric (dtype {array.dtype})") from None
    if not np.isfinite(out).all():
        raise ValueError(f"{path}: key {key!r} has NaN or inf values")
    return out


def _gender(data: dict[str, np.ndarray], path: Path) -> str:
    if "gender" not in data:
        return "neutral"
    raw = data["gender"]
    value = raw.item() if raw.shape == () else raw.reshape(-1)[0]
    text = (value.decode() if isinstance(value, bytes) else str(value)).strip().lower()
    if text not in ("male", "female", "neutral"):
        raise ValueError(f"{path}: key 'gender' must be male, female or neutral, got {text!r}")
    return text


def read_amass(path: str | Path) -> MocapClip:
    """Read an AMASS SMPL-H `.npz` into SMPL-22 world globals (metres, +Y up)."""
    path = Path(path)
    data = _load(path)
    poses = _finite(_require(data, "poses", path), "poses", path)
    if poses.ndim != 2 or poses.shape[1] < 3 * NUM_JOINTS or poses.shape[1] % 3:
        raise ValueError(
            f"{path}: key 'poses' must be (T, 156) axis-angle (at least 66 columns, a multiple "
            f"of 3), got shape {poses.shape}"
        )
    frames = poses.shape[0]
    if frames < 1:
        raise ValueError(f"{path}: key 'poses' has no frames")
    trans = _finite(_require(data, "trans", path), "trans", path)
    if trans.shape != (frames, 3):
        raise ValueError(f"{path}: key 'trans' must be ({frames}, 3) like poses, got {trans.shape}")
    fps_key = next((k for k in _FPS_KEYS if k in data), _FPS_KEYS[0])
    fps_arr = _finite(_require(data, fps_key, path), fps_key, path)
    if fps_arr.size != 1 or not fps_arr.item() > 0:
        raise ValueError(f"{path}: key {fps_key!r} must be one positive number, got {fps_arr}")
    gender = _gender(data, path)
    body = load_body("neutral" if gender == "neutral" else "male")

    local = rot.axis_angle_to_matrix(poses[:, : 3 * NUM_JOINTS].reshape(frames, NUM_JOINTS, 3))
    pelvis = trans + body.rest_joints[0]
    g_rot, g_pos = forward_kinematics_np(local, pelvis, body.offsets)
    meta = {
        "file": str(path),
        "length_scale": "1.0",
        "up_axis": "z (converted to y: -90 deg about X)",
        "gender": gender,
        "body": body.name,
        "body_source": body.source,
    }
    if "betas" in data:
        betas = _finite(data["betas"], "betas", path).reshape(-1)
        meta["betas_ignored"] = " ".join(f"{b:.4g}" for b in betas[:16])
    return MocapClip(
        name=clip_name(path),
        joint_names=list(JOINT_NAMES),
        parents=list(PARENTS),
        offsets=body.offsets,
        global_positions=g_pos @ ZUP_TO_YUP.T,
        global_rotations=ZUP_TO_YUP @ g_rot,
        fps=float(fps_arr.item()),
        source_format="amass",
        units_guess="m",
        meta=meta,
    )
