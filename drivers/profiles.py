"""Device profiles (TOML): which protocol a VID/PID speaks, sensor→role map, transform, defaults.

Shipped examples live in `drivers/profiles/`; users add their own in `~/.config/s2stream/profiles`
(or `$S2STREAM_PROFILE_DIR`), which take precedence over shipped ones with the same name. Adding a
device needs no code. File format: docs/protocol-trackers.md §Profiles.
"""

from __future__ import annotations

import logging
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.base import Role
from drivers.transforms import PRESETS
from drivers.validate import DEFAULT_ROLE_MAP

log = logging.getLogger(__name__)

SHIPPED_DIR = Path(__file__).resolve().parent / "profiles"
KINDS = ("hid", "serial", "usb")
PROTOCOLS = {"hid": ("pose37",), "usb": ("pose37",), "serial": ("cobs", "text")}
_TOP_KEYS = {
    "name",
    "description",
    "kind",
    "match",
    "protocol",
    "transform",
    "roles",
    "config",
    "calibration",
}


@dataclass(frozen=True)
class Profile:
    name: str
    kind: str
    protocol: str
    vid: int | None = None
    pid: int | None = None
    description: str = ""
    transform: str = "identity"
    roles: Mapping[int, Role] = field(default_factory=lambda: dict(DEFAULT_ROLE_MAP))
    config: Mapping[str, Any] = field(default_factory=dict)  # e.g. rate_hz, baud
    calibration: Mapping[str, Any] = field(default_factory=dict)  # defaults for calibration
    path: Path | None = None

    def matches(self, kind: str, vid: int | None, pid: int | None) -> bool:
        return self.kind == kind and self.vid is not None and (self.vid, self.pid) == (vid, pid)


def user_dir() -> Path:
    env = os.environ.get("S2STREAM_PROFILE_DIR")
    return Path(env) if env else Path.home() / ".config" / "s2stream" / "profiles"


def load_profile(path: Path) -> Profile:
    """Parse one profile file; errors name the file and the key."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    return profile_from_dict(data, path)


def profile_from_dict(data: Mapping[str, Any], path: Path) -> Profile:
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ValueError(
            f"{path}: unknown key {sorted(unknown)[0]!r}; accepted: {', '.join(sorted(_TOP_KEYS))}"
        )
    kind = _choice(data, "kind", KINDS, path)
    protocol = _choice(data, "protocol", PROTOCOLS[kind], path, default=PROTOCOLS[kind][0])
    vid, pid = _match(data.get("match", {}), path)
    return Profile(
        name=_string(data, "name", path, default=path.stem),
        kind=kind,
        protocol=protocol,
        vid=vid,
        pid=pid,
        description=_string(data, "description", path, default=""),
        transform=_choice(data, "transform", tuple(PRESETS), path, default="identity"),
        roles=_roles(data.get("roles"), path),
        config=_table(data, "config", path),
        calibration=_table(data, "calibration", path),
        path=path,
    )


def _string(data: Mapping[str, Any], key: str, path: Path, default: str) -> str:
    value = data.get(key, default)
    if not isinstance(value, str):
        raise ValueError(f"{path}: key {key!r} must be a string")
    return value


def _choice(
    data: Mapping[str, Any],
    key: str,
    accepted: tuple[str, ...],
    path: Path,
    default: str | None = None,
) -> str:
    value = data.get(key, default)
    if value is None:
        raise ValueError(f"{path}: missing key {key!r} (one of {', '.join(accepted)})")
    if value not in accepted:
        raise ValueError(f"{path}: key {key!r} = {value!r}; accepted: {', '.join(accepted)}")
    return str(value)


def _table(data: Mapping[str, Any], key: str, path: Path) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ValueError(f"{path}: [{key}] must be a table")
    return dict(value)


def _match(value: Any, path: Path) -> tuple[int | None, int | None]:
    if not isinstance(value, dict) or set(value) - {"vid", "pid"}:
        raise ValueError(f"{path}: [match] must be a table with keys vid, pid")
    ids = []
    for key in ("vid", "pid"):
        v = value.get(key)
        if v is not None and (not isinstance(v, int) or not 0 <= v <= 0xFFFF):
            raise ValueError(f"{path}: match.{key} must be an integer 0..0xFFFF (e.g. 0x1209)")
        ids.append(v)
    return ids[0], ids[1]


def _roles(value: Any, path: Path) -> dict[int, Role]:
    if value is None:
        return dict(DEFAULT_ROLE_MAP)
    if not isinstance(value, dict) or not value:
        raise ValueError(f'{path}: [roles] must map sensor ids to roles, e.g. 0 = "head"')
    roles: dict[int, Role] = {}
    for key, name in value.items():
        if not key.isdigit() or int(key) > 255:
            raise ValueError(f"{path}: roles key {key!r} must be a sensor id 0..255")
        try:
            roles[int(key)] = Role.from_name(str(name))
        except ValueError as exc:
            raise ValueError(f"{path}: roles.{key}: {exc}") from None
    return roles


def load_profiles() -> list[Profile]:
    """User profiles first, then shipped ones; a broken file is logged (naming it) and skipped."""
    found: dict[str, Profile] = {}
    for folder in (user_dir(), SHIPPED_DIR):
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.toml")):
            try:
                profile = load_profile(path)
            except (ValueError, OSError) as exc:
                log.warning("skipping profile: %s", exc)
                continue
            found.setdefault(profile.name, profile)
    return list(found.values())


def get_profile(name: str) -> Profile:
    """A profile by name, or a profile file path."""
    if name.endswith(".toml"):
        return load_profile(Path(name).expanduser())
    profiles = load_profiles()
    for p in profiles:
        if p.name == name:
            return p
    names = ", ".join(p.name for p in profiles) or "none"
    raise ValueError(
        f"unknown profile {name!r}; available: {names} (folders {user_dir()}, {SHIPPED_DIR})"
    )


def find_profile(kind: str, vid: int | None, pid: int | None) -> Profile | None:
    for p in load_profiles():
        if p.matches(kind, vid, pid):
            return p
    return None
