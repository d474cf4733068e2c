"""Decode throughput of the tracker wire formats on one core; prints one JSON object.

    .venv/bin/python bench/drivers_decode.py [N]

Per format: payloads/s for the bare parser (COBS frame deframe + CRC + unpack; $POSE line parse;
raw 37-byte unpack) and for the full per-sample path a source runs (parse + validation + transform
into a TrackerSample). Side by side in one run, so the figures compare.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable

from drivers.base import SourceStatus
from drivers.protocol import (
    FrameDeframer,
    LineDeframer,
    PosePayload,
    ProtocolError,
    encode_frame,
    encode_text,
    pack_pose,
    unpack_pose,
)
from drivers.transforms import SourceTransform
from drivers.validate import SampleValidator


def payloads(n: int) -> list[PosePayload]:
    return [
        PosePayload(1000 * i, i % 256, i % 3, 1, (0.1 * i, 1.6, -0.2), (0.0, 0.6, 0.0, 0.8), 0)
        for i in range(n)
    ]


def _unpack_all(items: list[bytes | ProtocolError]) -> list[PosePayload]:
    return [unpack_pose(i) for i in items if isinstance(i, bytes)]


def rate(n: int, fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return n / (time.perf_counter() - start)


def main(n: int) -> dict[str, object]:
    ps = payloads(n)
    cobs = b"".join(encode_frame(pack_pose(p)) for p in ps)
    text = b"".join(encode_text(p) for p in ps)
    raw = [pack_pose(p) for p in ps]

    def validated(decoded: list[PosePayload], preset: str) -> None:
        v = SampleValidator(SourceStatus(), transform=SourceTransform(preset))
        for i, p in enumerate(decoded):
            v.accept(p, i * 1_000_000)
        assert v.status.samples == n

    cobs_decoded = _unpack_all(FrameDeframer().feed(cobs))
    return {
        "bench": "drivers_decode",
        "payloads": n,
        "parse_per_s": {
            "cobs_frames": rate(n, lambda: _unpack_all(FrameDeframer().feed(cobs))),
            "text_lines": rate(n, lambda: LineDeframer().feed(text)),
            "raw_payload": rate(n, lambda: [unpack_pose(r) for r in raw]),
        },
        "validate_and_transform_per_s": {
            "identity": rate(n, lambda: validated(cobs_decoded, "identity")),
            "zup": rate(n, lambda: validated(cobs_decoded, "zup")),
        },
    }


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]) if len(sys.argv) > 1 else 20_000), indent=2))
