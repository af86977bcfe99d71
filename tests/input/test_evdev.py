"""The evdev backend fed real 24-byte ``struct input_event`` records through a FIFO."""

from __future__ import annotations

import ctypes
import math
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivesim.common.messages import Controls, GearSelector
from drivesim.common.runtime import Inbox
from drivesim.services.input.evdev_backend import (
    EV_ABS,
    EV_KEY,
    EV_SYN,
    EVIOCSFF,
    INPUT_EVENT,
    SYN_DROPPED,
    SYN_REPORT,
    EvdevBackend,
    FfEffect,
    eviocgabs,
    eviocgbit,
)
from drivesim.services.input.profile import load_profile
from drivesim.services.input.service import InputParams, InputService

ABS_X, ABS_Y, ABS_Z = 0x00, 0x01, 0x02
BTN_TRIGGER_HAPPY7 = 0x2C6
MS = 1_000_000


def record(ev_type: int, code: int, value: int, sec: int = 1_700_000_000, usec: int = 0) -> bytes:
    return INPUT_EVENT.pack(sec, usec, ev_type, code, value)


def report(sec: int = 1_700_000_000, usec: int = 0) -> bytes:
    return record(EV_SYN, SYN_REPORT, 0, sec, usec)


class Fifo:
    """A FIFO standing in for /dev/input/eventN; this end writes, the backend reads."""

    def __init__(self, path: Path) -> None:
        self.path = path
        os.mkfifo(path)
        self.fd: int | None = None

    def plug(self) -> None:
        self.fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)  # never blocks, with or without a reader

    def write(self, data: bytes) -> None:
        assert self.fd is not None
        assert os.write(self.fd, data) == len(data)

    def unplug(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


@pytest.fixture
def fifo(tmp_path: Path) -> Iterator[Fifo]:
    f = Fifo(tmp_path / "event-test")
    f.plug()
    try:
        yield f
    finally:
        f.unplug()


def test_kernel_layouts() -> None:
    assert INPUT_EVENT.size == 24
    assert ctypes.sizeof(FfEffect) == 48 and FfEffect.u.offset == 16
    # The numbers linux/input.h gives on x86-64.
    assert EVIOCSFF == 0x40304580
    assert eviocgbit(0x15, 16) == 0x80104535
    assert eviocgabs(0) == 0x80184540


def test_groups_apply_at_syn_report_with_the_report_time(fifo: Fifo) -> None:
    b = EvdevBackend(load_profile("g920"), str(fifo.path))
    b.open(0)
    r = b.poll(0)
    assert r.connected and r.fault == "" and b.ff_mode == "none"  # a FIFO has no force feedback
    assert r.axes == {ABS_X: 32767, ABS_Y: 255, ABS_Z: 255}  # at rest until the device speaks
    fifo.write(record(EV_ABS, ABS_X, 0) + record(EV_ABS, ABS_Y, 40) + record(EV_KEY, BTN_TRIGGER_HAPPY7, 1))
    r = b.poll(1)
    assert r.axes[ABS_X] == 32767 and r.buttons == set(), "nothing applies before SYN_REPORT"
    fifo.write(report(1_700_000_123, 456_789))
    r = b.poll(2)
    assert r.axes == {ABS_X: 0, ABS_Y: 40, ABS_Z: 255} and r.buttons == {BTN_TRIGGER_HAPPY7}
    assert r.stamp_ns == 1_700_000_123 * 10**9 + 456_789_000
    # A record split across two reads is put back together.
    data = record(EV_KEY, BTN_TRIGGER_HAPPY7, 0) + report(1_700_000_124)
    fifo.write(data[:30])
    assert b.poll(3).buttons == {BTN_TRIGGER_HAPPY7}
    fifo.write(data[30:])
    r = b.poll(4)
    assert r.buttons == set() and r.stamp_ns == 1_700_000_124 * 10**9
    assert b.groups == 2


def test_syn_dropped_discards_the_group_up_to_the_next_report(fifo: Fifo) -> None:
    b = EvdevBackend(load_profile("g920"), str(fifo.path))
    b.open(0)
    fifo.write(record(EV_ABS, ABS_Y, 10) + report())
    assert b.poll(0).axes[ABS_Y] == 10
    fifo.write(
        record(EV_ABS, ABS_Y, 20)
        + record(EV_SYN, SYN_DROPPED, 0)
        + record(EV_ABS, ABS_Y, 30)
        + report()
        + record(EV_ABS, ABS_Y, 50)
        + report()
    )
    r = b.poll(1)
    assert r.axes[ABS_Y] == 50 and b.dropped_groups == 1 and b.groups == 2


def test_evdev_controls_unplug_and_reconnect(fifo: Fifo) -> None:
    values = {"backend": "evdev", "device": str(fifo.path), "throttle_tau_s": 0.0, "brake_tau_s": 0.0}
    core = InputService(InputParams.from_mapping({**values, "reconnect_interval_s": 0.05}))
    core.start(0)

    def step(t_ms: int) -> Controls:
        msg = core.step(t_ms * MS, Inbox())[0][1]
        assert isinstance(msg, Controls)
        return msg

    try:
        fifo.write(record(EV_ABS, ABS_X, 49152) + record(EV_ABS, ABS_Y, 0) + record(EV_KEY, BTN_TRIGGER_HAPPY7, 1))
        fifo.write(report(1_700_000_200, 1))
        c = step(1)
        assert c.source == "evdev" and c.fault == ""
        assert c.steering_wheel_angle == pytest.approx(-math.radians(450) * (49152 / 65535 * 2 - 1), rel=1e-6)
        assert (c.throttle, c.brake, c.gear_selector) == (1.0, 0.0, GearSelector.REVERSE)
        assert c.device_stamp_ns == 1_700_000_200 * 10**9 + 1000
        fifo.unplug()
        c = step(2)
        assert c.fault.startswith("device unplugged") and (c.throttle, c.brake) == (0.0, 1.0)
        assert c.gear_selector is GearSelector.REVERSE  # the selected gear is remembered
        c = step(100)  # retried after the interval, still no writer: still faulted, no crash
        assert c.fault != "" and c.brake == 1.0
        fifo.plug()
        c = step(200)
        assert c.fault == "" and c.throttle == 0.0 and c.brake == 0.0  # back, at rest
        fifo.write(record(EV_ABS, ABS_Z, 0) + report())
        assert step(201).brake == 1.0
        assert core.status_detail()["connects"] == 2 and core.counters.get("faults") == 1
    finally:
        core.stop(0)


def test_missing_node_is_a_fault(tmp_path: Path) -> None:
    b = EvdevBackend(load_profile("g920"), str(tmp_path / "event99"))
    b.open(0)
    r = b.poll(0)
    assert not r.connected and "No such file" in r.fault
