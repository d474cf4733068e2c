"""Time `read_mocap` (parse + FK) over whole mocap folders; prints one JSON object.

    .venv/bin/python bench/read_mocap_corpus.py [FOLDER ...]

Default folders: the two Bandai Namco BVH corpora under ../shared/data. Single process, so the
figure is per core.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from pathlib import Path

from model.data.readers import find_mocap_files, read_mocap

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap"
DEFAULT = [SHARED / "bandai-namco-1" / "bvh", SHARED / "bandai-namco-2" / "bvh"]


def time_folder(folder: Path) -> dict[str, object]:
    files = find_mocap_files([folder])
    frames, failures = 0, []
    units: Counter[str] = Counter()
    start = time.perf_counter()
    for path in files:
        try:
            clip = read_mocap(path)
        except ValueError as exc:
            failures.append(str(exc))
            continue
        frames += clip.num_frames
        units[clip.units_guess] += 1
    seconds = time.perf_counter() - start
    return {
        "folder": str(folder),
        "files": len(files),
        "frames": frames,
        "seconds": round(seconds, 2),
        "frames_per_s": round(frames / seconds) if seconds > 0 else None,
        "units_guess": dict(units),
        "failures": failures[:5],
        "num_failures": len(failures),
    }


def main(argv: list[str]) -> int:
    folders = [Path(a) for a in argv] or [f for f in DEFAULT if f.is_dir()]
    results = [time_folder(f) for f in folders]
    print(
        json.dumps(
            {
                "folders": results,
                "total_files": sum(int(str(r["files"])) for r in results),
                "total_frames": sum(int(str(r["frames"])) for r in results),
                "total_seconds": round(sum(float(str(r["seconds"])) for r in results), 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
