"""`s2stream devices` runs on any machine: JSON lists devices and per-transport problems."""

from __future__ import annotations

import json

import pytest

from service.cli import main


def test_devices_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["devices", "--json", "--all"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"devices", "errors"}
    assert set(out["errors"]) <= {"hid", "serial", "usb"}
    for d in out["devices"]:
        assert d["kind"] in {"hid", "serial", "usb"} and d["url"].startswith(d["kind"] + ":")


def test_devices_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["devices", "--kind", "serial"]) == 0
    assert capsys.readouterr().out.strip()
