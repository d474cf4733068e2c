"""Source URL pieces shared by the registry and the scheme factories: the parsed URL, VID:PID,
numeric options, the role-map option and profile/option resolution into `SourceOptions`."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from drivers.base import Role
from drivers.device import Backoff, SourceOptions
from drivers.profiles import Profile, find_profile, get_profile
from drivers.transforms import SourceTransform

COMMON_OPTIONS = ("profile", "transform", "roles", "backoff", "backoff_cap")


@dataclass(frozen=True)
class SourceUrl:
    raw: str
    scheme: str
    target: str  # what follows the scheme (and "//"), before "?"
    options: Mapping[str, str]

    def vid_pid(self) -> tuple[int, int]:
        return parse_vid_pid(self.target, self.raw)

    def int_option(self, key: str, default: int | None = None) -> int | None:
        return _number(self, key, int, default)

    def float_option(self, key: str, default: float | None = None) -> float | None:
        return _number(self, key, float, default)


def parse_vid_pid(text: str, url: str = "") -> tuple[int, int]:
    vid, sep, pid = text.partition(":")
    try:
        if not sep or not (1 <= len(vid) <= 4 and 1 <= len(pid) <= 4):
            raise ValueError
        return int(vid, 16), int(pid, 16)
    except ValueError:
        raise ValueError(f"{url or text}: expected VID:PID in hex, e.g. 1209:0007") from None


def _number(url: SourceUrl, key: str, kind: type, default: Any) -> Any:
    value = url.options.get(key)
    if value is None:
        return default
    try:
        number = kind(value)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise ValueError(f"{url.raw}: option {key}={value!r} is not {what}") from None
    if number < 0:
        raise ValueError(f"{url.raw}: option {key} must not be negative")
    return number


def _roles(url: SourceUrl) -> dict[int, Role] | None:
    text = url.options.get("roles")
    if text is None:
        return None
    roles: dict[int, Role] = {}
    for item in text.split(","):
        sensor, sep, name = item.partition(":")
        if not sep or not sensor.isdigit():
            raise ValueError(f"{url.raw}: roles must look like 0:head,1:left_hand,2:right_hand")
        try:
            roles[int(sensor)] = Role.from_name(name)
        except ValueError as exc:
            raise ValueError(f"{url.raw}: {exc}") from None
    return roles


def resolve_profile(url: SourceUrl, kind: str, vid: int | None, pid: int | None) -> Profile | None:
    name = url.options.get("profile")
    if name:
        profile = get_profile(name)
        if profile.kind != kind:
            raise ValueError(
                f"{url.raw}: profile {profile.name!r} is for {profile.kind}:, not {kind}:"
            )
        return profile
    return find_profile(kind, vid, pid)


def source_options(url: SourceUrl, profile: Profile | None, **overrides: Any) -> SourceOptions:
    """SourceOptions from the profile, then the URL's common options, then `overrides`."""
    preset = url.options.get("transform") or (profile.transform if profile else "identity")
    try:
        transform = SourceTransform(preset)
    except ValueError as exc:
        raise ValueError(f"{url.raw}: {exc}") from None
    base = Backoff()
    try:
        backoff = Backoff(
            url.float_option("backoff", base.base_s) or 0.0,
            url.float_option("backoff_cap", base.cap_s) or 0.0,
        )
    except ValueError as exc:
        raise ValueError(f"{url.raw}: {exc}") from None
    roles = _roles(url) or (dict(profile.roles) if profile else None)
    options = SourceOptions(role_map=roles, transform=transform, backoff=backoff)
    return dataclasses.replace(options, **overrides) if overrides else options
