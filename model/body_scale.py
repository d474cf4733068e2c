"""Body size: the user's scale S against the model's body, and moving positions between them.

The model was trained on one body (SMPL neutral, betas 0: the cache's skeleton, with the Bandai
actors' root heights, which put that skeleton's feet on the floor). A user of another size is
S = stature / `rest_stature()` times that body. Before the model, tracker positions are divided
by S about the floor (`to_model_space`), so the model sees a body of its own size; after it, the
published pose keeps the model's local rotations and is drawn on the ×S skeleton, placed by the
tracked head, which puts the root translation at S times the model's.

S comes from, in order: the session's create body, the calibration (its measured height), or an
online estimate from the head's height above the floor while the user stands
(`StatureEstimator`: provisional from the first standing frames, frozen once it has seen
enough of them). Numpy only: the service
reads it without the model.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from model.skeleton import HEAD, load_body

ScaleSource = Literal["create", "calibration", "estimated", "estimating", "none"]
MIN_SCALE, MAX_SCALE = 0.6, 1.5  # 1.0–2.5 m users; outside it a measurement is wrong
# The rest skeleton's foot joints sit this far above the floor (as drivers/calibration.py's
# FOOT_JOINT_ABOVE_FLOOR: the SMPL mean body's sole under its ankle/toe joints).
_FOOT_JOINT_ABOVE_FLOOR = 0.055
# Standing head-joint height of the training body over its rest height: the training actors'
# natural stance (a slight bend of neck and knees) against the upright rest pose. Measured with
# `StatureEstimator` on Bandai training clips (`bench/body_scale.py --reference`).
STANCE_RATIO = 0.989
PROVISIONAL_STEP = 0.01  # a provisional estimate moves in steps of 1 % (1.7 cm of stature)


@dataclass(frozen=True)
class BodyScale:
    """S and where it came from."""

    value: float = 1.0
    source: ScaleSource = "none"

    def __post_init__(self) -> None:
        check_scale(self.value)

    def to_json(self) -> dict[str, float | str]:
        return {"scale": round(self.value, 4), "source": self.source}


def check_scale(s: float) -> float:
    if not MIN_SCALE <= s <= MAX_SCALE:
        raise ValueError(
            f"body scale {s:.3f} is outside [{MIN_SCALE}, {MAX_SCALE}] (a 1.0–2.5 m user); "
            "check the height given or the calibration's floor"
        )
    return float(s)


def rest_head_height() -> float:
    """The rest skeleton's head joint above the floor (metres)."""
    j = load_body("neutral").rest_joints
    return float(j[HEAD, 1] - min(j[10, 1], j[11, 1]) + _FOOT_JOINT_ABOVE_FLOOR)


def to_model_space(p: np.ndarray, s: float, floor: float) -> np.ndarray:
    """World positions (..., 3) → the model's body size: divided by S about the floor point
    below the world origin. S = 1 returns the input unchanged (bit for bit)."""
    if s == 1.0:
        return p
    out = np.array(p, dtype=np.asarray(p).dtype, copy=True)
    out /= s
    out[..., 1] += floor * (1.0 - 1.0 / s)
    return out


def to_world_space(p: np.ndarray, s: float, floor: float) -> np.ndarray:
    """The inverse of `to_model_space`."""
    if s == 1.0:
        return p
    out = np.array(p, dtype=np.asarray(p).dtype, copy=True)
    out[..., 1] -= floor * (1.0 - 1.0 / s)
    out *= s
    return out


class StatureEstimator:
    """S from the head tracker's height above the floor while the user stands.

    A frame is standing when the head's height changed by less than `still_mps` over the last
    `span` frames (a span, not one frame: tracker noise alone would look like motion) and is
    above half the model body's standing head height (not sitting or crouching). The estimate is
    a high quantile of the standing heights (a user mostly stands upright; a bow or a crouch
    lowers the head, nothing raises it) over `STANCE_RATIO` × `rest_head_height()`. From the
    first standing frames it is provisional, rounded to `PROVISIONAL_STEP` (the skeleton changes
    size a few times, not every frame); after `frames` standing frames it is frozen.
    """

    def __init__(
        self,
        fps: float = 30.0,
        *,
        frames: int = 30,
        quantile: float = 0.9,
        still_mps: float = 0.15,
        span: int = 6,
    ) -> None:
        if frames < 1 or not 0.0 < quantile <= 1.0 or still_mps <= 0 or span < 2:
            raise ValueError("frames must be ≥ 1, quantile in (0, 1], still_mps > 0, span ≥ 2")
        self.window_s = (span - 1) / fps
        self.frames, self.quantile, self.still_mps = frames, quantile, still_mps
        self.reference = STANCE_RATIO * rest_head_height()
        self._heights: list[float] = []
        self.span = span
        self._recent: deque[float] = deque(maxlen=span)
        self.value: float | None = None  # the estimate so far (None before a standing frame)
        self.frozen = False

    def add(self, head_height: float) -> float | None:
        """Feed one frame's head height above the floor (m); the estimate so far, or None."""
        if self.frozen or not np.isfinite(head_height):
            return self.value
        self._recent.append(head_height)
        recent = self._recent
        moving = abs(recent[-1] - recent[0]) / self.window_s >= self.still_mps
        if len(recent) < self.span or moving or head_height <= 0.5 * self.reference:
            return self.value
        self._heights.append(head_height)
        high = float(np.quantile(self._heights, self.quantile)) / self.reference
        if len(self._heights) >= self.frames:
            self.frozen = True
            self.value = float(np.clip(high, MIN_SCALE, MAX_SCALE))
        else:
            step = round(high / PROVISIONAL_STEP) * PROVISIONAL_STEP
            self.value = float(np.clip(step, MIN_SCALE, MAX_SCALE))
        return self.value


__all__ = [
    "MAX_SCALE",
    "MIN_SCALE",
    "PROVISIONAL_STEP",
    "STANCE_RATIO",
    "BodyScale",
    "ScaleSource",
    "StatureEstimator",
    "check_scale",
    "rest_head_height",
    "to_model_space",
    "to_world_space",
]
