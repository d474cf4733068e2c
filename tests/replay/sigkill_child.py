"""Child process for test_sigkill: records continuously and reports progress on stdout.

Usage: python sigkill_child.py OUT.mcap MODE   (MODE: busy | idle)
Each progress line is ``written N T`` (N samples handed to the recorder, T = time.monotonic()
right after). In idle mode it writes a burst, waits until the background thread has flushed it,
prints ``flushed N`` and sleeps until killed.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from drivers.base import Role, TrackerSample
from replay.recorder import Recorder
from replay.schemas import SessionMeta


def sample(i: int) -> TrackerSample:
    pos = np.array([i * 1e-3, 1.0, 0.0])
    return TrackerSample(
        Role(i % 3), i * 1_000_000, pos, np.array([0.0, 0.0, 0.0, 1.0]), seq=i % 256
    )


def main() -> None:
    path, mode = sys.argv[1], sys.argv[2]
    rec = Recorder(path, SessionMeta("test"), flush_interval_s=0.25)
    i = 0
    if mode == "idle":
        for i in range(200):
            rec.write_sample(sample(i))
        chunks = rec.status.chunks
        while rec.status.chunks == chunks:
            time.sleep(0.01)
        print(f"flushed {200}", flush=True)
        time.sleep(3600)
    while True:
        rec.write_sample(sample(i))
        i += 1
        if i % 50 == 0:
            print(f"written {i} {time.monotonic()}", flush=True)
            time.sleep(0.01)  # ~5k samples/s: above a real session, not a disk benchmark


if __name__ == "__main__":
    main()
