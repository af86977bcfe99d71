"""The platform service with real processes: a real router, the SMC3 emulator on a real pty
behind pyserial, and commands over Zenoh."""

from __future__ import annotations

import itertools
import math
import os
import random
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivesim.common.bus import Bus
from drivesim.common.messages import ControlReply, ControlRequest, PlatformCommand, PlatformMode, Pose
from drivesim.common.runtime import wait_until
from drivesim.services.platform.envelope import EnvelopeLimits
from drivesim.services.platform.kinematics import KinematicsConfig, SeatPose, pose_to_counts
from tests.conftest import Rig
from tests.support.arming import arm_until_active

pytestmark = pytest.mark.slow


class Stream:
    """A cueing stand-in: publishes one PlatformCommand per 90 Hz frame from a thread."""

    def __init__(self, bus: Bus, instance: str = "study") -> None:
        self.pub = bus.publisher("platform_command", instance=instance)
        self.instance = instance
        self.pose = Pose(pitch=0.0, roll=0.0, yaw=0.0)
        self.frame = 0
        self.running = True
        self.last_sent_wall_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def pitch(self) -> float:
        return self.pose.pitch

    @pitch.setter
    def pitch(self, value: float) -> None:
        self.pose = Pose(pitch=value, roll=self.pose.roll, yaw=self.pose.yaw)

    def _run(self) -> None:
        period = 1 / 90
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self.running:
                self.frame += 1
                self.pub.put(
                    PlatformCommand(
                        frame=self.frame,
                        pose=self.pose,
                        instance=self.instance,
                        algorithm="test",
                    )
                )
                self.last_sent_wall_ns = time.time_ns()
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


def control(bus: Bus, service: str, op: str, **args: object) -> ControlReply:
    res = bus.query("control", ControlRequest(op=op, args=dict(args)), service=service, instance="main")
    assert res.replies, f"{service} did not answer {op}"
    return res.replies[0][1]


@pytest.fixture
def stack(rig: Rig, tmp_path: Path) -> Iterator[tuple[Rig, Bus, Stream, str]]:
    link = str(tmp_path / f"smc3-{uuid.uuid4().hex[:6]}")
    rig.drivesim("run", "emulator", "--set", f'link="{link}"')
    rig.drivesim("run", "platform", "--set", f'serial_port="{link}"')
    with rig.client() as bus:
        stream = Stream(bus)
        try:
            yield rig, bus, stream, link
        finally:
            stream.close()


def wait_mode(bus: Bus, mode: PlatformMode, timeout_s: float) -> bool:
    sub = bus.subscriber("platform_state", "latest")
    try:
        return wait_until(lambda: (s := sub.latest()) is not None and s.msg.mode is mode, timeout_s)
    finally:
        sub.close()


def arm_and_wait_active(bus: Bus) -> None:
    state = bus.subscriber("platform_state", "latest")
    assert wait_until(lambda: (s := state.latest()) is not None and s.msg.link_ok, 20.0), "no link"
    arm_until_active(bus, 20.0)


def platform_detail(bus: Bus) -> dict:
    res = bus.query("status", service="platform", instance="main")
    assert res.replies, "the platform did not answer status"
    return dict(res.replies[0][1].detail)


def _answers(bus: Bus) -> bool:
    return bool(bus.query("status", service="platform", instance="main").replies)


def emulator_detail(bus: Bus) -> dict:
    res = bus.query("status", service="emulator", instance="main")
    assert res.replies, "the emulator did not answer status"
    return dict(res.replies[0][1].detail)


def emulator_targets(bus: Bus) -> int:
    res = bus.query("status", service="emulator", instance="main")
    return int(res.replies[0][1].detail["target_frames"])


def test_silence_parks_within_120_ms(stack: tuple[Rig, Bus, Stream, str]) -> None:
    _, bus, stream, _ = stack
    stream.pitch = math.radians(3.0)  # tilted, so parking has somewhere to go
    arm_and_wait_active(bus)
    state = bus.subscriber("platform_state", "latest")
    assert wait_until(lambda: (s := state.latest()) is not None and s.msg.limited.pitch > math.radians(2.9), 15)
    events = bus.subscriber("platform_events", "queue")
    states = bus.subscriber("platform_state", "queue")
    stream.running = False  # the cueing stream stops
    parking = events.wait_for(lambda e: e.to_mode is PlatformMode.PARKING, 2.0)
    assert parking is not None and parking.reason == "watchdog"
    first_park_write = states.wait_for(lambda s: s.mode is PlatformMode.PARKING and s.write_stamp_ns > 0, 2.0)
    assert first_park_write is not None
    delay_ms = (first_park_write.write_stamp_ns - stream.last_sent_wall_ns) / 1e6
    assert delay_ms <= 120.0, delay_ms
    assert wait_mode(bus, PlatformMode.PARKED, 10.0)


def test_unplug_faults_within_50_ms_and_replug_needs_rearm(stack: tuple[Rig, Bus, Stream, str]) -> None:
    _, bus, stream, _ = stack
    stream.pitch = math.radians(2.0)
    arm_and_wait_active(bus)
    events = bus.subscriber("platform_events", "queue")
    t0 = time.time_ns()
    assert control(bus, "emulator", "unplug").ok
    fault = events.wait_for(lambda e: e.to_mode is PlatformMode.FAULT, 2.0)
    assert fault is not None and fault.reason == "serial_fault"
    assert (fault.stamp_ns - t0) / 1e6 <= 50.0, (fault.stamp_ns - t0) / 1e6

    assert control(bus, "emulator", "replug").ok
    opens = platform_detail(bus)["port_opens"]
    state = bus.subscriber("platform_state", "latest")
    # The port is back, but reopening it would reset a stock SMC3 (drive to mid-travel): the
    # platform never does that by itself. Commands keep coming: none of them may move the seat.
    time.sleep(0.3)  # what the emulator still had of the writes before the unplug is counted first
    before = emulator_targets(bus)
    time.sleep(1.5)
    assert platform_detail(bus)["port_opens"] == opens and not platform_detail(bus)["link_ok"]
    assert emulator_targets(bus) == before
    refused = control(bus, "platform", "reconnect")
    assert not refused.ok and "mid-travel" in refused.error  # it says what the seat will do
    held = emulator_detail(bus)["positions"]
    assert control(bus, "platform", "reconnect", confirm=True).ok
    assert wait_until(lambda: (s := state.latest()) is not None and s.msg.link_ok, 10.0)
    # Commands keep coming: none of them may move the seat. The open reset the controller: wait
    # out its bootloader (1 s), then give the hold the time a seat needs to settle.
    assert wait_until(lambda: not emulator_detail(bus)["in_bootloader"], 5.0)
    time.sleep(1.0)
    # The open reset the controller (the unplug dropped DTR): it drove towards mid-travel until the
    # platform held it where it was measured. Nothing else: the firmware holds where the seat is.
    detail = emulator_detail(bus)
    assert detail["resets"] >= 1
    for was, now, target in zip(held, detail["positions"], detail["targets"], strict=True):
        assert abs(now - was) <= 30 and abs(target - now) <= 4, (
            held,
            detail["positions"],
            detail["targets"],
        )  # 8-bit read-back
    before = emulator_targets(bus)
    assert control(bus, "platform", "arm").ok is False  # fault latched: reset first
    assert wait_until(lambda: control(bus, "platform", "reset").ok, 5.0)
    arm_and_wait_active(bus)
    assert emulator_targets(bus) > before


# R8 asks for 100 restarts at random poses: DRIVESIM_R8_RESTARTS=100 by hand, with --timeout=0 and -s
# (5-10 s a restart on this VM); CI runs 1.
R8_RESTARTS = int(os.environ.get("DRIVESIM_R8_RESTARTS", "1"))
R8_HELD_COUNTS = 6  # 8-bit read-back (4 counts) plus rounding: a restart from anywhere else is > 40 off


def _tilted_pose(rng: random.Random) -> Pose:
    """A pose inside the default envelope (80 % of each bound and of the front travel) that turns at
    least one motor more than 60 counts off centre, so a restart that did not start there shows."""
    lim, kin = EnvelopeLimits(), KinematicsConfig()
    while True:
        pitch = rng.uniform(0.8 * lim.pitch_min_deg, 0.8 * lim.pitch_max_deg)
        roll = rng.uniform(-0.8, 0.8) * lim.roll_max_deg
        yaw = rng.uniform(-0.8, 0.8) * lim.yaw_max_deg
        g = kin.geometry
        if g.pitch_gain * abs(pitch) + g.roll_gain * abs(roll) > 0.8 * lim.front_travel_deg:
            continue
        pose = SeatPose(math.radians(pitch), math.radians(roll), math.radians(yaw))
        if max(abs(c - 512) for c in pose_to_counts(pose, kin)) > 60:
            return Pose(pitch=pose.pitch, roll=pose.roll, yaw=pose.yaw)


def _writes_since(bus: Bus, index: int) -> list[list[float]]:
    """Every whole target write ([time_s, A, B, C]) the emulator received from write ``index`` on."""
    writes: list[list[float]] = []
    while True:
        reply = control(bus, "emulator", "frames", since_index=index + len(writes))
        assert reply.ok, reply.error
        chunk = reply.result["frames"]
        assert isinstance(chunk, list)
        if not chunk:
            return writes
        writes += chunk


def test_kill_9_and_restart_resumes_from_the_measured_position(stack: tuple[Rig, Bus, Stream, str]) -> None:
    """kill -9 the platform with the seat tilted, start a new one: every target it writes, from the
    first, is where the seat was held. By hand, R8's 100 at random poses: DRIVESIM_R8_RESTARTS=100."""
    rig, bus, stream, link = stack
    rng = random.Random(8)
    kin = KinematicsConfig()  # the platform's default, as started here
    worst = 0.0
    events: list[str] = []  # a fault or park, not caused by a restart (a loaded host), at most 10
    started = time.monotonic()
    judged = 0
    for trial in itertools.count():
        if judged == R8_RESTARTS:
            break
        stream.pose = Pose(pitch=math.radians(4.0), roll=0.0, yaw=0.0) if trial == 0 else _tilted_pose(rng)
        if trial == 0:
            arm_and_wait_active(bus)
        want = pose_to_counts(SeatPose(stream.pose.pitch, stream.pose.roll, stream.pose.yaw), kin)

        def at_pose(want: tuple[int, int, int] = want) -> bool:
            # Targets on the pose's counts and the motors standing on them (the emulator's own
            # positions, not the 8-bit read-back): what the firmware holds is where the seat is.
            d = emulator_detail(bus)
            return all(
                abs(t - c) <= 1 and abs(p - t) <= 1.0
                for p, t, c in zip(d["positions"], d["targets"], want, strict=True)
            )

        while not wait_until(at_pose, 15.0):
            # Not R8's subject, and the safe answers: on the way to the pose the platform latched a
            # fault (a starved read-back: `feedback_lost`) or parked (this test's own stream thread,
            # not real-time, late by > 100 ms: `watchdog`). Counted and printed; re-arm, go on.
            detail = platform_detail(bus)
            assert detail["mode"] in ("fault", "parked") and len(events) < 10, (trial, stream.pose, detail, events)
            events.append(f"restart {trial + 1}: {detail['mode']} ({detail['reason']})")
            arm_until_active(bus, 30.0, reset_latched=True)
        platform = [p for p in rig.procs if "platform" in p.args and p.poll() is None]  # type: ignore[operator]
        assert len(platform) == 1
        platform[0].send_signal(signal.SIGKILL)
        platform[0].wait()
        held = emulator_detail(bus)["positions"]
        assert max(abs(h - 512) for h in held) > 40, (trial, held)  # the firmware holds the tilted seat
        first_new = control(bus, "emulator", "frames", since_index=0, max=1).result["total"]
        assert isinstance(first_new, int)

        rig.drivesim("run", "platform", "--set", f'serial_port="{link}"')
        # Restarted after a crash: the port its predecessor held stays closed until the operator
        # reconnects (a stock SMC3 would reset on the open, with someone maybe seated).
        assert wait_until(lambda: _answers(bus), 20.0), trial
        time.sleep(0.5)
        assert platform_detail(bus)["port_opens"] == 0 and not platform_detail(bus)["link_ok"], trial
        assert control(bus, "platform", "reconnect", confirm=True).ok, trial
        arm_and_wait_active(bus)
        writes: list[list[float]] = []

        def wrote(writes: list[list[float]] = writes, since: int = first_new) -> bool:
            writes[:] = _writes_since(bus, since)  # ACTIVE can come before a target reaches the emulator
            return bool(writes)

        assert wait_until(wrote, 5.0), trial
        mode = platform_detail(bus)
        if mode["mode"] != "active":
            # It left ACTIVE (on this VM: `feedback_lost`) before its writes were read: some of them
            # may be the park, which moves the seat. Not judged; counted, and the loop goes on.
            assert len(events) < 10, (trial, mode, events)
            events.append(f"restart {trial + 1}: {mode['mode']} ({mode['reason']}) before the check, not judged")
            arm_until_active(bus, 30.0, reset_latched=True)
            continue
        # No jump: the new process started where the seat was and no target it wrote ever left it.
        offs = [max(abs(w[1 + i] - held[i]) for i in range(3)) for w in writes]
        off = max(offs)
        assert off <= R8_HELD_COUNTS, (trial, stream.pose, held, writes[offs.index(off)], f"write {offs.index(off)}")
        worst = max(worst, off)
        judged += 1
        if R8_RESTARTS > 1:
            held_at = [round(h) for h in held]
            print(f"R8 restart {trial + 1}: held {held_at}, {len(writes)} writes, at most {off:.0f} off", flush=True)
    print(
        f"\nR8: {trial} kill -9 + restarts at random poses in {time.monotonic() - started:.0f} s, {judged} judged: "
        f"every target written after each until ACTIVE within {worst:.0f} counts of the held position; "
        f"not caused by a restart: {events or 'nothing'}"
    )
