"""Subscribe to a pose stream and print a line per frame.

python examples/subscribe.py ws://127.0.0.1:8000/v1/sessions/ID/pose --frames 30
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from service.client import PoseStream, ServiceError


async def main(args: argparse.Namespace) -> None:
    async with PoseStream(
        args.url,
        token=args.token,
        format=args.format,
        rotation=args.rotation,
        positions=True,
        binary_version=args.binary_version,
    ) as stream:
        assert stream.hello is not None
        print(f"hello: {stream.hello['protocol']} v{stream.hello['version']}, "
              f"{len(stream.hello['skeleton']['joint_names'])} joints, "
              f"untrained={stream.hello['untrained']}")  # fmt: skip
        n = 0
        async for f in stream:
            latency = (f.t_publish_ns - f.t_capture_ns) / 1e6
            head = f.joints[15] if f.joints is not None else None
            print(f"seq {f.seq:6d}  root {f.root_translation.round(3)}  head {head}  "
                  f"capture→publish {latency:6.1f} ms  "
                  f"stride {f.stride}  flags {f.flags}")  # fmt: skip
            n += 1
            if args.frames and n >= args.frames:
                break


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("url")
    p.add_argument("--token", default=None)
    p.add_argument("--format", default="binary", choices=["json", "binary"])
    p.add_argument("--rotation", default="quat", choices=["quat", "rot6d", "axis_angle", "matrix"])
    p.add_argument("--binary-version", type=int, choices=[1, 2], default=None,
                   help="binary frame version to ask for (default: the server's)")  # fmt: skip
    p.add_argument("--frames", type=int, default=0, help="stop after N frames (0: never)")
    try:
        asyncio.run(main(p.parse_args()))
    except ServiceError as exc:  # refused: bad token, unknown session, …
        sys.exit(f"subscribe: {exc}")
    except OSError as exc:  # nothing listening, name not resolved
        sys.exit(f"subscribe: cannot connect: {exc}")
    except KeyboardInterrupt:
        sys.exit(130)
