"""What the platform service accepts from the bus and from the operator, checked where it enters:
the source of a command is the key it came on, the source table is bounded, a switch to an
instance that is not there is refused (``use`` and ``params.set active`` alike), ``tune`` only on a
still seat with consistent values that it reads back, and an exception in the loop parks.

The service runs in-process on a manual clock against the replay's ideal controller (an SMC3
that answers every poll), so each rule is tested at the service's own entry points."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.common.bus import Received
from drivesim.common.clock import ManualClock
from drivesim.common.config import ConfigError
from drivesim.common.messages import PlatformCommand, PlatformMode, Pose
from drivesim.common.runtime import ControlError, Inbox
from drivesim.common.topics import topic
from drivesim.services.platform import smc3
from drivesim.services.platform.envelope import RejectReason
from drivesim.services.platform.kinematics import SeatPose
from drivesim.services.platform.service import MAX_SOURCES, PlatformParams, PlatformService
from tests.replay.stack import PlantLink, UnclaimedPort

RIG = "unit"
PERIOD_NS = round(1e9 / 90)


def command_key(instance: str) -> str:
    return topic("platform_command").key_for(RIG, instance=instance)


def known(pose: SeatPose | None) -> SeatPose:
    assert pose is not None
    return pose


class Harness:
    def __init__(self, **params: object) -> None:
        self.clock = ManualClock(0)
        p = PlatformParams.from_mapping(dict(params))
        link = PlantLink(self.clock, p.safety_config().kinematics)
        self.svc = PlatformService(p, "main", link=link, claim=UnclaimedPort(), clock=self.clock, estop_signal=None)
        self.frames: dict[str, int] = {}
        self.sender_clock_ns = 0  # how far the senders' wall clock is ahead of this host's
        self.svc.start(self.clock.now_ns())

    @property
    def mode(self) -> PlatformMode:
        assert self.svc.safety is not None
        return self.svc.safety.mode

    def step(self, commands: list[tuple[str, PlatformCommand]] = ()) -> list:  # type: ignore[assignment]
        self.clock.advance(PERIOD_NS)
        now = self.clock.now_ns()
        inbox = Inbox()
        inbox.put_queued("commands", [Received(msg, key, now, 0) for key, msg in commands])
        return self.svc.step(now, inbox)

    def command(
        self, key_instance: str, pitch: float = 0.0, payload_instance: str | None = None, stamp_offset_ns: int = 0
    ):
        """A command as its sender's shell stamps it now (``stamp_offset_ns``: stamped that much
        later than now); it arrives at the next step, one frame period later."""
        frame = self.frames[key_instance] = self.frames.get(key_instance, 0) + 1
        msg = PlatformCommand(
            frame=frame,
            pose=Pose(pitch=pitch, roll=0.0, yaw=0.0),
            instance=payload_instance if payload_instance is not None else key_instance,
            algorithm="test",
            stamp_ns=self.clock.wall_ns() + self.sender_clock_ns + stamp_offset_ns,
        )
        return command_key(key_instance), msg

    def run(self, seconds: float, *instances: str, pitch: float = 0.0) -> None:
        for _ in range(round(seconds * 90)):
            self.step([self.command(i, pitch) for i in instances])

    def engage(self, instance: str = "study") -> None:
        self.run(0.6, instance)  # the firmware version is asked every 0.5 s until answered twice
        self.svc.control("arm", {}, self.clock.now_ns())
        for _ in range(90 * 15):
            self.step([self.command(instance)])
            if self.mode is PlatformMode.ACTIVE:
                return
        raise AssertionError(f"never active: {self.mode}")


@pytest.fixture
def rig() -> Iterator[Harness]:
    h = Harness()
    yield h
    h.svc.link.close()


def test_the_key_names_the_source_not_the_payload(rig: Harness) -> None:
    rig.engage("study")
    svc = rig.svc
    # Another instance claiming to be "study" in its payload: not followed.
    for _ in range(90):
        rig.step([rig.command("study", 0.0), rig.command("other", math.radians(5.0), payload_instance="study")])
    assert svc.safety is not None
    assert abs(known(svc.safety.commanded_pose)[0]) < 1e-9
    assert svc.counters.get("commands_instance_mismatch") >= 90
    assert set(svc.selector.sources) == {"study", "other"}


def test_the_source_table_is_bounded(rig: Harness) -> None:
    rig.engage("study")
    for n in range(5 * MAX_SOURCES):
        rig.step([rig.command("study"), rig.command(f"junk{n}")])
    assert len(rig.svc.selector.sources) <= MAX_SOURCES and "study" in rig.svc.selector.sources
    assert rig.mode is PlatformMode.ACTIVE


def _park_by_silence(h: Harness, seconds: float) -> None:
    for _ in range(round(seconds * 90)):
        h.step()
    assert h.mode in (PlatformMode.PARKING, PlatformMode.PARKED), h.mode


def test_a_source_that_starts_over_after_a_silence_is_followed_again_once_armed(rig: Harness) -> None:
    # Physics (or a telemetry source) restarted under a running platform: its cueing's frame ids
    # start again from 1. After the silence has parked the seat, that is a new stream, not junk.
    rig.engage("study")
    rig.run(1.0, "study")
    assert rig.frames["study"] > 100
    _park_by_silence(rig, 0.6)
    rig.frames["study"] = 0
    rig.run(0.5, "study", pitch=math.radians(2.0))
    assert rig.svc.counters.get("source_restarts") == 1
    assert rig.svc.selector.sources["study"].frame == rig.frames["study"]  # taken: not dropped as old
    assert rig.mode in (PlatformMode.PARKING, PlatformMode.PARKED)  # no motion without the operator
    rig.engage("study")
    rig.run(2.0, "study", pitch=math.radians(2.0))
    assert rig.svc.safety is not None
    assert abs(known(rig.svc.safety.limited_pose)[0] - math.radians(2.0)) < 1e-3  # follows the new stream


def test_frame_ids_that_start_over_without_a_silence_are_dropped(rig: Harness) -> None:
    rig.engage("study")
    rig.run(1.0, "study")
    before = rig.frames["study"]
    rig.frames["study"] = 0  # while ACTIVE: junk or a replay, not a new stream
    rig.run(0.1, "study")
    assert rig.svc.selector.sources["study"].frame == before
    _park_by_silence(rig, 0.6)
    rig.frames["study"] = before
    rig.run(0.3, "study")  # live again (parked) ...
    rig.frames["study"] = 0
    rig.run(0.2, "study")  # ... then old ids with no silence before them: still dropped
    assert rig.svc.selector.sources["study"].frame == before + 27
    assert rig.svc.counters.get("source_restarts") == 0
    assert rig.svc.counters.get("commands_out_of_order") >= 27


MS = 1_000_000


def test_r6_out_of_order_and_duplicate_frames_are_counted_and_never_executed(rig: Harness) -> None:
    rig.engage("study")
    rig.run(0.5, "study")
    svc, safety = rig.svc, rig.svc.safety
    assert safety is not None
    before = svc.counters.get("commands_out_of_order")
    newest = rig.frames["study"]
    for frame in (newest, newest - 3):  # a duplicate, then an older frame, both asking for 5°
        rig.frames["study"] = frame - 1
        rig.step([rig.command("study", math.radians(5.0))])
        rig.step()
    assert svc.counters.get("commands_out_of_order") == before + 2
    assert abs(known(safety.commanded_pose)[0]) < 1e-9


def test_r6_the_source_stamp_is_checked_stale_and_future_are_never_executed(rig: Harness) -> None:
    rig.engage("study")
    rig.run(0.5, "study")
    svc, safety = rig.svc, rig.svc.safety
    assert safety is not None
    stale_before = svc.counters.get("frames_stale")
    # Arrives fresh, but stamped 71 ms before its arrival (held up on the way): skipped at its slot.
    rig.step([rig.command("study", math.radians(5.0), stamp_offset_ns=-60 * MS)])
    rig.step()
    assert svc.counters.get("frames_stale") == stale_before + 1
    assert abs(known(safety.commanded_pose)[0]) < 1e-9
    # Stamped 64 ms after its arrival: the gate refuses it as from the future.
    rig.step([rig.command("study", math.radians(5.0), stamp_offset_ns=75 * MS)])
    rig.step()
    assert safety.gate.rejected[RejectReason.FUTURE] == 1
    assert abs(known(safety.commanded_pose)[0]) < 1e-9
    # Within the 50 ms either way: followed.
    rig.step([rig.command("study", math.radians(5.0), stamp_offset_ns=40 * MS)])
    rig.step()
    assert abs(known(safety.commanded_pose)[0] - math.radians(5.0)) < 1e-9


def test_r6_a_sender_whose_clock_is_off_never_moves_the_seat_and_status_says_by_how_much() -> None:
    h = Harness()
    try:
        h.sender_clock_ns = 2_000 * MS  # another host, its clock 2 s ahead (no chrony)
        h.run(0.6, "study")
        h.svc.control("arm", {}, h.clock.now_ns())
        h.run(2.0, "study")
        assert h.mode is PlatformMode.ARMING  # never a valid stream: no soft start
        assert h.svc.safety is not None and h.svc.safety.gate.rejected[RejectReason.FUTURE] > 100
        offset_ms = h.svc.status_detail()["sources"]["study"]["clock_offset_ms"]
        assert abs(offset_ms - (2_000 - PERIOD_NS / MS)) < 1.0, offset_ms
    finally:
        h.svc.link.close()


def test_status_counts_the_read_backs_it_set_aside(rig: Harness) -> None:
    """A corrupt answer (no checksum in the protocol) is set aside, and the operator sees it."""
    rig.run(0.6, "study")
    assert rig.svc.status_detail()["read_back"] == {"outliers": 0, "stale_replies": 0}
    safety = rig.svc.safety
    assert safety is not None
    # Motor A answers from far beyond where it could have travelled since its last answer.
    safety.feed_serial(rig.clock.now_ns(), smc3.encode_position_reply(1, 1000, 1000))
    rig.run(0.1, "study")
    assert rig.svc.status_detail()["read_back"]["outliers"] == 1


def test_params_set_active_to_a_missing_instance_is_refused_mid_motion(rig: Harness) -> None:
    rig.engage("study")
    with pytest.raises(ControlError, match="not publishing"):
        rig.svc.check_params({"active": "nonexistent"}, rig.clock.now_ns())
    rig.run(0.5, "study")
    assert rig.mode is PlatformMode.ACTIVE and rig.svc.selector.active == "study"


def test_params_set_active_through_the_shell_is_refused_and_not_stored() -> None:
    # The same rule through the shell's params.set path (check_params runs before the update).
    from drivesim.common.messages import ControlRequest
    from drivesim.common.runtime import ServiceShell

    h = Harness()
    h.engage("study")
    shell = ServiceShell.__new__(ServiceShell)  # only _handle is used: no bus needed
    shell.core, shell.service = h.svc, "platform"
    shell.counters = h.svc.counters
    reply = shell._handle(ControlRequest(op="params.set", args={"active": "ghost"}), h.clock.now_ns())
    assert not reply.ok and "not publishing" in reply.error
    assert h.svc.p.active == "study"


def _to_fault(h: Harness) -> None:
    h.engage("study")
    assert h.svc.safety is not None
    h.svc.safety.estop(h.clock.now_ns())
    h.run(0.5, "study")
    assert h.mode is PlatformMode.ESTOP


def test_tune_only_on_a_still_seat(rig: Harness) -> None:
    rig.engage("study")
    with pytest.raises(ControlError, match="silent or parked"):
        rig.svc.control("tune", {"kp": 1.2}, rig.clock.now_ns())
    assert rig.svc.safety is not None
    rig.svc.safety.estop(rig.clock.now_ns())
    rig.run(0.5, "study")
    with pytest.raises(ControlError, match="silent or parked"):
        rig.svc.control("tune", {"kp": 1.2}, rig.clock.now_ns())


@pytest.mark.parametrize(
    ("values", "error"),
    [
        ({"cutoff_min": 100, "clip_min": 100}, "cutoff_min"),
        ({"cutoff_min": 120, "clip_min": 90}, "cutoff_min"),
        ({"clip_min": 130}, "narrower"),
        ({"pwm_min": 120, "pwm_max": 100}, "pwm_min"),
        ({"save": "no"}, "save must be true or false"),
        ({"save": 1}, "save must be true or false"),
        ({"motors": []}, "motors"),
    ],
)
def test_tune_refuses_inconsistent_values(rig: Harness, values: dict, error: str) -> None:
    rig.run(0.6, "study")
    writes = rig.svc.link.bytes_written
    with pytest.raises(ControlError, match=error):
        rig.svc.control("tune", values, rig.clock.now_ns())
    assert rig.svc.link.bytes_written == writes  # nothing reached the controller


def test_tune_reads_back_and_saves_only_when_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    # A controller that keeps what it is told and answers parameter reads (the replay's ideal one
    # does not know parameters: give it the firmware's parameter store).
    h = Harness()
    stored: dict[str, tuple[int, int]] = {}
    saved: list[bytes] = []
    forgets: set[str] = set()  # letters this controller does not keep
    link = h.svc.link
    assert isinstance(link, PlantLink)
    plain_write = link.write

    def write(data: bytes) -> bool:
        for cmd, d1, d2 in smc3.decode_commands(data):
            c = chr(cmd)
            if c in smc3.PARAMETER_LETTERS:
                stored[c] = (0, 0) if c in forgets else (d1, d2)
            elif c == "r" and chr(d2) in stored:
                link._replies += smc3.encode_frame(d2, *stored[chr(d2)])
            elif c == "s":
                saved.append(data)
        return plain_write(data)

    monkeypatch.setattr(link, "write", write)
    h.run(0.6, "study")
    result = h.svc.control("tune", {"kp": 1.25, "motors": [1, 2]}, h.clock.now_ns())
    assert result["verified"] and not result["saved"] and saved == []
    assert stored["D"] == (0, 125) and stored["E"] == (0, 125) and "F" not in stored
    result = h.svc.control("tune", {"kp": 1.3, "motors": [1], "save": True}, h.clock.now_ns())
    assert result["saved"] and len(saved) == 1
    # A controller that does not keep a value: the read-back differs, nothing is saved.
    forgets.add("D")
    with pytest.raises(ControlError, match="did not read back"):
        h.svc.control("tune", {"kp": 1.4, "motors": [1], "save": True}, h.clock.now_ns())
    assert len(saved) == 1


def break_every_step(rig: Harness, monkeypatch: pytest.MonkeyPatch) -> None:
    """Engaged and following, then an exception in every step from here on."""
    rig.engage("study")
    rig.run(1.0, "study", pitch=math.radians(4.0))

    def broken(now_ns: int, **_: object):
        raise ValueError("injected")

    monkeypatch.setattr(rig.svc.selector, "next_command", broken)


def test_an_exception_in_the_step_parks_the_seat(rig: Harness, monkeypatch: pytest.MonkeyPatch) -> None:
    break_every_step(rig, monkeypatch)
    svc = rig.svc
    rig.run(3.0, "study", pitch=math.radians(4.0))
    assert svc.safety is not None
    assert svc.counters.get("step_errors") > 0 and "injected" in svc.last_error
    assert rig.mode is PlatformMode.FAULT
    assert abs(known(svc.safety.limited_pose)[0]) < 1e-6  # parked, then latched


def test_a_step_that_keeps_failing_does_not_make_the_loop_spin(rig: Harness, monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop runs at real-time priority: were it woken at once after each failed step, it would
    take its core from the kernel's serial work (the read-back the park needs) for as long as the
    fault lasts. After every failing step, the next wake-up lies ahead, at a slot or an own tick."""
    break_every_step(rig, monkeypatch)
    svc = rig.svc
    errors_before = svc.counters.get("step_errors")
    for _ in range(3 * 90):
        rig.step([rig.command("study", math.radians(4.0))])
        now = rig.clock.now_ns()
        wake = svc.next_wakeup_ns(now)
        assert wake is not None and wake > now, f"woken again at once ({(wake or 0) - now} ns ahead)"
    assert svc.counters.get("step_errors") - errors_before == 3 * 90


FINITE_EXTREMES = st.one_of(
    st.sampled_from([1e308, -1e308, 5e-324, -0.0, 1e6, -1e6, math.pi]),
    st.floats(allow_nan=False, allow_infinity=False),
)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["study", "x" * 1000, "", "other"]), FINITE_EXTREMES, st.integers(-(2**63), 2**63 - 1)
        ),
        min_size=1,
        max_size=40,
    )
)
def test_any_well_typed_command_stream_keeps_the_seat_inside_the_envelope(batch) -> None:
    h = Harness()
    h.engage("study")
    core = h.svc.safety
    assert core is not None
    for instance, value, frame in batch:
        msg = PlatformCommand(frame=frame, pose=Pose(pitch=value, roll=value, yaw=value), instance=instance,
                              algorithm="x")  # fmt: skip
        h.step([(command_key(instance or "study"), msg), h.command("study")])
        pose = core.limited_pose
        assert pose is not None and core.region.distance_outside(pose) <= 1e-9
    h.svc.link.close()


def test_config_refuses_a_negative_port_wait() -> None:
    with pytest.raises(ConfigError):
        PlatformParams.from_mapping({"port_wait_s": -1.0})
