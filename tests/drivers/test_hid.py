"""HID source through the fake hidapi: reports, configuration, haptics, hot-plug, open errors."""

from __future__ import annotations

import asyncio

import pytest

from drivers.base import ErrorKind, Role
from drivers.device import Backoff, SourceOptions
from drivers.hid import (
    CONFIG_STRUCT,
    HAPTIC_STRUCT,
    HidConfig,
    HidSource,
    enumerate_hid,
    report_descriptor,
)
from drivers.protocol import POSE_PAYLOAD_SIZE, pack_pose
from drivers.registry import open_source
from replay.fake_hid import FakeHidApi, FakeHidDevice
from tests.drivers.harness import eventually, pose, take

VID, PID = 0x1209, 0x0001
FAST = SourceOptions(backoff=Backoff(0.001, 0.004))


def make(config: dict[str, int] | None = None) -> tuple[FakeHidDevice, FakeHidApi, HidSource]:
    dev = FakeHidDevice(VID, PID, serial="A1")
    api = FakeHidApi([dev])
    return dev, api, HidSource(VID, PID, options=FAST, hid_module=api, config=config)


def test_unknown_report_id_and_short_report_are_counted_separately() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        dev.push_report(b"\x07" + pack_pose(pose(1, 100)))  # unknown report id
        dev.push_report(b"\x01" + pack_pose(pose(2, 200))[:20])  # truncated
        dev.push_payload(pack_pose(pose(3, 300)))
        (sample,) = await take(src, 1)
        assert sample.seq == 3
        assert src.status.errors[ErrorKind.UNKNOWN_REPORT] == 1
        assert src.status.errors[ErrorKind.LENGTH] == 1
        await src.close()

    asyncio.run(main())


def test_rate_is_configured_by_feature_report_on_open_and_on_request() -> None:
    async def main() -> None:
        dev, _, src = make(config={"rate_hz": 250})
        await src.open()
        assert dev.feature_reports[2] == HidConfig(250).report()
        await src.configure(500, sensor_mask=0b011)
        assert await src.read_config() == HidConfig(500, 0b011)
        await src.close()

    asyncio.run(main())


def test_haptic_writes_output_report_3_to_the_roles_sensor() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        await src.haptic(Role.RIGHT_HAND, strength=0.5, duration_s=0.2, led_rgb=(255, 0, 8))
        (report,) = dev.written
        assert HAPTIC_STRUCT.unpack(report) == (3, 2, 128, 200, 255, 0, 8)
        with pytest.raises(ValueError, match="strength"):
            await src.haptic(Role.HEAD, strength=2.0)
        await src.close()
        with pytest.raises(OSError, match="not connected"):
            await src.haptic(Role.HEAD)

    asyncio.run(main())


def test_hot_plug_disconnect_is_reported_and_replug_resumes() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        dev.push_payload(pack_pose(pose(1, 1_000)))
        assert [s.seq for s in await take(src, 1)] == [1]
        reader = asyncio.ensure_future(take(src, 2))
        dev.unplug()
        await eventually(lambda: not src.status.connected)  # seen by the worker's next read
        assert src.status.errors[ErrorKind.DISCONNECT] == 1
        assert src.status.reconnects == 0
        dev.replug()
        await eventually(lambda: src.status.connected)
        # Resumes without restart; the device may have rebooted, so history starts afresh.
        dev.push_payload(pack_pose(pose(0, 50)))
        dev.push_payload(pack_pose(pose(1, 60)))
        got = await reader
        assert [s.seq for s in got] == [0, 1]
        assert src.status.reconnects == 1
        assert src.status.errors[ErrorKind.DISCONNECT] == 1
        assert dev.opens == 2
        await src.close()

    asyncio.run(main())


def test_reconnect_backs_off_while_device_stays_away() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        dev.unplug()
        reader = asyncio.ensure_future(take(src, 1))
        await eventually(lambda: "reconnect failed" in (src.status.last_error or ""))
        assert not src.status.connected and src.status.reconnects == 0
        dev.replug()
        await eventually(lambda: src.status.connected)
        dev.push_payload(pack_pose(pose(5, 10)))
        got = await reader
        assert got[0].seq == 5 and src.status.reconnects == 1
        await src.close()

    asyncio.run(main())


def test_backoff_delays_grow_and_cap() -> None:
    b = Backoff(0.1, 1.0, 2.0)
    assert [b.delay(i) for i in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    with pytest.raises(ValueError):
        Backoff(2.0, 1.0)


def test_open_failure_names_target_and_lists_devices() -> None:
    async def main() -> None:
        api = FakeHidApi([FakeHidDevice(0x046D, 0xC52B)])
        src = HidSource(VID, PID, serial="nope", hid_module=api)
        with pytest.raises(OSError, match=r"1209:0001 serial 'nope'.*046d:c52b"):
            await src.open()

    asyncio.run(main())


def test_open_by_path_and_by_serial_picks_the_right_device() -> None:
    async def main() -> None:
        a, b = FakeHidDevice(VID, PID, serial="A"), FakeHidDevice(VID, PID, serial="B")
        api = FakeHidApi([a, b])
        by_serial = open_source("hid://1209:0001?serial=B", hid_module=api)
        by_path = open_source(f"hid://?path={a.path.decode()}", hid_module=api)
        await by_serial.open()
        await by_path.open()
        assert (a.opens, b.opens) == (1, 1)
        assert by_serial.info.ids["serial"] == "B" and by_path.info.ids["serial"] == "A"
        b.push_payload(pack_pose(pose(9, 9)))
        assert (await take(by_serial, 1))[0].seq == 9
        await by_serial.close()
        await by_path.close()

    asyncio.run(main())


def test_enumerate_lists_plugged_devices() -> None:
    dev = FakeHidDevice(VID, PID, serial="S")
    api = FakeHidApi([dev, FakeHidDevice(0x046D, 0xC52B)])
    infos = enumerate_hid(api)
    assert [(i.vid, i.pid) for i in infos] == [(VID, PID), (0x046D, 0xC52B)]
    assert infos[0].serial == "S" and infos[0].usage_page == 0xFF00
    dev.unplug()
    assert len(enumerate_hid(api)) == 1


def _report_sizes(desc: bytes) -> tuple[int, dict[tuple[str, int], int]]:
    """Usage page and bytes per (main item, report id) of a HID report descriptor."""
    mains = {0x8: "input", 0x9: "output", 0xB: "feature"}
    page, size, count, report_id, i = 0, 0, 0, 0, 0
    sizes: dict[tuple[str, int], int] = {}
    while i < len(desc):
        prefix = desc[i]
        n = (0, 1, 2, 4)[prefix & 3]
        value = int.from_bytes(desc[i + 1 : i + 1 + n], "little")
        kind, tag = (prefix >> 2) & 3, prefix >> 4
        if kind == 1:  # global items
            page = value if tag == 0 else page
            size = value if tag == 7 else size
            report_id = value if tag == 8 else report_id
            count = value if tag == 9 else count
        elif kind == 0 and tag in mains:
            key = (mains[tag], report_id)
            sizes[key] = sizes.get(key, 0) + size * count // 8
        i += 1 + n
    return page, sizes


def test_shipped_descriptor_matches_the_protocol() -> None:
    page, sizes = _report_sizes(report_descriptor())
    assert page == 0xFF00
    assert sizes == {
        ("input", 1): POSE_PAYLOAD_SIZE,
        ("feature", 2): CONFIG_STRUCT.size - 1,
        ("output", 3): HAPTIC_STRUCT.size - 1,
    }


def test_open_twice_keeps_one_handle_and_reopen_after_close_works() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        await src.open()
        assert dev.opens == 1
        await src.close()
        await src.open()
        dev.push_payload(pack_pose(pose(1, 1)))
        assert (await take(src, 1))[0].seq == 1 and dev.opens == 2
        await src.close()

    asyncio.run(main())
