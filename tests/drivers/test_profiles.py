"""Device profiles: shipped examples, user folder precedence, matching, errors naming file+key."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.base import Role
from drivers.profiles import SHIPPED_DIR, find_profile, get_profile, load_profile, load_profiles


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def test_shipped_examples_load_and_cover_every_kind() -> None:
    profiles = {p.name: p for p in load_profiles()}
    assert {"s2-reference-hid", "hobby-serial-text", "s2-reference-usb"} <= set(profiles)
    hid = profiles["s2-reference-hid"]
    assert (hid.kind, hid.vid, hid.pid, hid.protocol) == ("hid", 0x1209, 0x0007, "pose37")
    assert hid.config["rate_hz"] == 250
    assert hid.roles == {0: Role.HEAD, 1: Role.LEFT_HAND, 2: Role.RIGHT_HAND}
    usb = profiles["s2-reference-usb"]
    assert usb.roles[0] is Role.RIGHT_HAND and usb.transform == "unity"
    serial = profiles["hobby-serial-text"]
    assert (serial.protocol, serial.transform, serial.config["baud"]) == ("text", "zup", 115200)
    assert all(p.path is not None and p.path.parent == SHIPPED_DIR for p in profiles.values())


def test_find_by_vid_pid_and_kind() -> None:
    p = find_profile("hid", 0x1209, 0x0007)
    assert p is not None and p.name == "s2-reference-hid"
    assert find_profile("usb", 0x1209, 0x0007) is None
    assert find_profile("hid", 0xDEAD, 0xBEEF) is None


def test_user_profile_overrides_shipped_and_adds_a_device(isolated_profile_dir: Path) -> None:
    write(
        isolated_profile_dir,
        "mine.toml",
        """
name = "s2-reference-hid"
kind = "hid"
transform = "zup"
[match]
vid = 0x1209
pid = 0x0007
""",
    )
    write(
        isolated_profile_dir,
        "glove.toml",
        """
name = "glove"
kind = "usb"
[match]
vid = 0x2222
pid = 0x0001
[roles]
4 = "left_hand"
""",
    )
    assert get_profile("s2-reference-hid").transform == "zup"
    glove = find_profile("usb", 0x2222, 0x0001)
    assert glove is not None and glove.roles == {4: Role.LEFT_HAND} and glove.protocol == "pose37"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('kind = "hid"\ncolour = 1\n', "unknown key 'colour'"),
        ('name = "x"\n', "missing key 'kind'"),
        ('kind = "bluetooth"\n', "key 'kind' = 'bluetooth'; accepted: hid, serial, usb"),
        ('kind = "serial"\nprotocol = "slip"\n', "accepted: cobs, text"),
        ('kind = "hid"\ntransform = "left"\n', "accepted: identity, unity, zup"),
        ('kind = "hid"\n[match]\nvid = "1209"\n', "match.vid must be an integer"),
        ('kind = "hid"\n[roles]\n0 = "tail"\n', "roles.0: unknown tracker role 'tail'"),
        ('kind = "hid"\n[roles]\nhead = "head"\n', "roles key 'head'"),
        ('kind = "hid"\nconfig = 3\n', "[config] must be a table"),
        ("kind = [\n", "invalid TOML"),
    ],
)
def test_bad_profiles_name_the_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path, "bad.toml", text)
    with pytest.raises(ValueError) as err:
        load_profile(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


def test_a_broken_user_profile_is_skipped_with_a_warning(
    isolated_profile_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    write(isolated_profile_dir, "broken.toml", "kind = 3\n")
    names = [p.name for p in load_profiles()]
    assert "s2-reference-hid" in names and "broken" not in names
    assert "broken.toml" in caplog.text


def test_get_profile_by_name_path_or_error(tmp_path: Path) -> None:
    path = write(tmp_path, "p.toml", 'kind = "usb"\n')
    assert get_profile(str(path)).name == "p"
    with pytest.raises(ValueError, match=r"unknown profile 'nope'; available: .*s2-reference-hid"):
        get_profile("nope")
