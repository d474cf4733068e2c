"""Test recordings: a mocap clip (the bundled CMU walk by default) as a 90 Hz tracker recording
with its ground truth.

The clip is played forward then back (a walk there and a backward walk home), so a looped
replay continues smoothly: looping a short clip itself teleports the trackers back at every
loop, and every 4 s model window after the first loop would hold that jump.

Made here with the project's own readers and recorder (what `s2stream data to-recording` does),
so the service tests do not depend on a shipped file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drivers.assembler import slerp
from drivers.base import TRACKED_ROLES, TrackerSample
from model.data.readers import read_mocap
from model.data.retarget import retarget
from model.skeleton import load_body
from replay import schemas as sc
from replay.recorder import Recorder

ASSETS = Path(__file__).resolve().parents[2] / "assets"
T0_NS = 10_000_000_000
DEVICE_T0_US = 5_000_000


def make_walk_recording(path: Path, rate_hz: float = 90.0) -> Path:
    """The bundled CMU walk (02_01)."""
    return make_recording(path, ASSETS / "cmu" / "02_01.amc.gz", ASSETS / "cmu" / "02.asf", rate_hz)


def make_recording(path: Path, mocap: Path, asf: Path | None = None, rate_hz: float = 90.0) -> Path:
    """A mocap file (BVH, or AMC with its ASF) as a tracker recording with its ground truth."""
    clip = retarget(read_mocap(mocap, asf=asf))
    pos, quat = clip.tracker_poses()
    g_rot, joints = clip.fk()
    there_and_back = np.r_[0 : clip.num_frames, clip.num_frames - 2 : 0 : -1]
    pos, quat, joints = pos[there_and_back], quat[there_and_back], joints[there_and_back]
    root, local_quat = clip.root_translation[there_and_back], clip.local_quat[there_and_back]
    n = len(there_and_back)
    duration_s = (n - 1) / clip.fps
    meta = sc.SessionMeta(
        software_version="test", source_url=f"mocap:{mocap.name}", calibration=None
    )
    with Recorder(path, meta, skeleton_offsets=load_body("neutral").offsets) as rec:
        for k in range(int(duration_s * rate_hz) + 1):
            t = k / rate_hz
            x = t * clip.fps
            i = min(int(x), n - 2)
            a = x - i
            for role_i, role in enumerate(TRACKED_ROLES):
                p = (1 - a) * pos[i, role_i] + a * pos[i + 1, role_i]
                q = slerp(quat[i, role_i], quat[i + 1, role_i], a)
                rec.write_sample(
                    TrackerSample(
                        role=role,
                        t_host_ns=T0_NS + int(t * 1e9) + role_i * 1000,
                        position=p,
                        orientation=q,
                        t_device_us=DEVICE_T0_US + int(t * 1e6),
                        seq=k % 256,
                        device_id="walk",
                    )
                )
        for i in range(n):
            rec.write_ground_truth(
                sc.PoseRecord(
                    seq=i,
                    t_capture_ns=T0_NS + int(i / clip.fps * 1e9),
                    t_publish_ns=T0_NS + int(i / clip.fps * 1e9),
                    root_translation=root[i],
                    rotations=local_quat[i],
                    joints=joints[i],
                )
            )
    del g_rot
    return path


def ground_truth_joints(path: Path) -> np.ndarray:
    from replay.reader import read_recording

    rec = read_recording(path)
    return np.stack([p.joints for p in rec.ground_truth if p.joints is not None])
