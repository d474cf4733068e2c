"""`s2stream` command line: one module per command group, each exposing `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from service import __version__

# Command modules under service/cli/; each adds its sub-commands. Listed here so `--help` shows all.
COMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "serve",
    "data",
    "train",
    "evaluate",
    "devices",
    "record",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="s2stream",
        description="Real-time, scene-aware full-body SMPL pose streaming from three VR trackers.",
    )
    parser.add_argument("--version", action="version", version=f"s2stream {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"service.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as exc:
        # User-facing errors (bad file, bad option): one clear line, no traceback.
        print(f"s2stream: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
