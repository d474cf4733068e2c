"""`MocapClip`: a source skeleton's motion as read from a file, before retargeting.

Readers (BVH, ASF/AMC, AMASS) all produce this: world-space global joint positions and rotations in
metres, converted to the project's +Y-up right-handed frame, plus the skeleton's names and parents.
Retargeting works from these globals only, never from raw channel values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MocapClip:
    """joint_names/parents: the source skeleton (parents[i] < i, root -1).

    offsets: (J, 3) rest offsets from the parent, metres, in the +Y-up world frame.
    global_positions: (T, J, 3) metres; global_rotations: (T, J, 3, 3), +Y-up world frame.
    units_guess: what the reader concluded about the file's length unit (e.g. "cm", "m").
    """

    name: str
    joint_names: list[str]
    parents: list[int]
    offsets: np.ndarray
    global_positions: np.ndarray
    global_rotations: np.ndarray
    fps: float
    source_format: str
    units_guess: str
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.global_positions.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.fps if self.fps > 0 else 0.0

    def index(self, joint: str) -> int:
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise KeyError(f"{self.name}: no joint {joint!r}") from None
