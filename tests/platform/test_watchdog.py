"""R2, setpoint-loss failsafe, as the reference states it: the stream of valid setpoints stops
(at a random moment, with the seat moving), and the first park frame must leave within 120 ms
of the last valid one (max, not mean; the core's own bound is the 100 ms watchdog, judged one
write slot ahead), park at ≤ 10°/s and ≤ 20°/s² in real time once the seat's own motion has been
braked within the envelope's limits, and reach the park pose ± 0.5° within 3 s.

The core runs as the shell runs it (commands, own 5 ms ticks, write-slot wake-ups) with an ideal
plant. CI runs 15 stops; the reference's 1000 are a by-hand run: DRIVESIM_R2_TRIALS=1000 with
--timeout=0 and -s (about 2 s of CPU a stop; progress every 50)."""

from __future__ import annotations

import itertools
import math
import os
import random

from drivesim.common.bus import Received
from drivesim.common.clock import ManualClock
from drivesim.common.messages import PlatformCommand, Pose
from drivesim.common.runtime import Inbox
from drivesim.common.topics import topic
from drivesim.services.platform import smc3
from drivesim.services.platform.core import Mode, SafetyController
from drivesim.services.platform.kinematics import KinematicsConfig, SeatPose, counts_to_pose
from drivesim.services.platform.service import PlatformParams, PlatformService
from tests.platform.platform_sim import MS, Drive, PoseFn, real_time_violations
from tests.replay.stack import PlantLink, UnclaimedPort

TRIALS = int(os.environ.get("DRIVESIM_R2_TRIALS", "15"))
FRAME_NS = round(1e9 / 90)


def test_every_stop_of_the_setpoints_starts_a_park_within_120_ms() -> None:
    rng = random.Random(2)
    worst_ms = 0.0
    for trial in range(TRIALS):
        d = Drive()
        amp, hz, phase = math.radians(rng.uniform(2, 8)), rng.uniform(0.2, 1.5), rng.uniform(0, 6.3)
        d.arm(lambda _t: (0.0, 0.0, 0.0))
        t = d.now

        def pose(
            now_ns: int, amp: float = amp, hz: float = hz, phase: float = phase, start_ns: int = t
        ) -> tuple[float, float, float]:
            w = 2 * math.pi * hz * (now_ns - start_ns) / 1e9 + phase
            amp *= min(1.0, (now_ns - start_ns) / 1e9)  # fade in from the armed, level seat
            return (amp * math.sin(w) * 0.6, amp * math.cos(w), 0.3 * amp * math.sin(0.5 * w))

        # Move for a random while, with the arrivals jittered, then the stream stops.
        arrivals = [t + k * FRAME_NS + rng.randrange(0, 3 * MS) for k in range(1, rng.randrange(30, 200))]
        d.run(arrivals, pose, arrivals[-1] + 1)
        last_valid = arrivals[-1]
        frames_before = len(d.plant.frames)
        d.run([], pose, last_valid + 3500 * MS)
        written = zip(d.plant.frames[frames_before:], d.write_modes[frames_before:], strict=True)
        park = [frame for frame, (before, after) in written if Mode.PARKING in (before, after)]
        assert park, f"trial {trial}: no park frame"
        delay_ms = (park[0][0] - last_valid) / 1e6
        worst_ms = max(worst_ms, delay_ms)
        assert delay_ms <= 120.0, (trial, delay_ms)
        assert delay_ms <= 100.0 + 1e-6, (trial, delay_ms)  # the core's own bound: the watchdog itself
        cfg = d.safety.config
        # A seat moving at up to 30°/s is first braked within the envelope's limits (it cannot
        # slow to 10°/s at 20°/s² without travelling far); from then on the park's own limits.
        assert not real_time_violations(park, cfg.limits, cfg.kinematics)
        settled = [f for f in park if f[0] >= park[0][0] + 300 * MS]
        violations = real_time_violations(
            settled, cfg.limits, cfg.kinematics, rate_deg_s=cfg.watchdog_park_rate_deg_s,
            accel_deg_s2=cfg.watchdog_park_accel_deg_s2,
        )  # fmt: skip
        assert not violations, (trial, violations[:3])
        assert d.safety.mode is Mode.PARKED, (trial, d.safety.mode)
        rest = counts_to_pose(d.plant.frames[-1][1], cfg.kinematics)
        assert max(abs(a - b) for a, b in zip(rest, SeatPose(0.0, 0.0, 0.0), strict=True)) <= math.radians(0.5)
        parked_at = next(t for t, _c, m, _w in d.steps if m is Mode.PARKED)
        assert parked_at - last_valid <= 3000 * MS, (trial, (parked_at - last_valid) / 1e6)
        if (trial + 1) % 50 == 0:  # a by-hand run of 1000 takes long: show how far it got (with -s)
            print(f"R2: {trial + 1} of {TRIALS} stops, worst first park frame so far {worst_ms:.1f} ms", flush=True)
    print(f"\nR2: {TRIALS} stops, first park frame at most {worst_ms:.1f} ms after the last valid setpoint")


# -- the service as its shell steps it ------------------------------------------------------------


class _WritesLink(PlantLink):
    """The replay's ideal SMC3, noting when target frames are written."""

    def __init__(self, clock: ManualClock, kinematics: KinematicsConfig) -> None:
        super().__init__(clock, kinematics)
        self.frames: list[tuple[int, tuple[int, int, int]]] = []

    def write(self, data: bytes) -> bool:
        targets = dict(smc3.decode_targets(data))
        if targets:
            self.frames.append((self.manual_clock.now_ns(), (targets["A"], targets["B"], targets["C"])))
        return super().write(data)


class _Shell:
    """PlatformService on a manual clock, stepped only when its ``next_wakeup_ns`` comes, as the
    runtime's loop does with nothing else going on: commands are pulled, so an arrival wakes
    nothing; it waits in the inbox for the next step. Records each step: (time, mode before,
    mode after, target frames written)."""

    KEY = topic("platform_command").key_for("unit", instance="study")

    def __init__(self) -> None:
        self.clock = ManualClock(0)
        p = PlatformParams()
        self.link = _WritesLink(self.clock, p.safety_config().kinematics)
        self.svc = PlatformService(p, "main", link=self.link, claim=UnclaimedPort(), clock=self.clock,
                                   estop_signal=None)  # fmt: skip
        self.svc.start(0)
        self.frame = 0
        self.steps: list[tuple[int, Mode, Mode, int]] = []

    @property
    def safety(self) -> SafetyController:
        assert self.svc.safety is not None
        return self.svc.safety

    def run(self, arrivals_ns: list[int], pose_fn: PoseFn, end_ns: int) -> None:
        waiting = sorted(arrivals_ns)
        while True:
            now = self.clock.now_ns()
            wake = self.svc.next_wakeup_ns(now)
            now = max(now, wake if wake is not None else end_ns)
            if now >= end_ns:
                self.clock.set(end_ns)
                return
            self.clock.set(now)
            inbox = Inbox()
            taken = []
            while waiting and waiting[0] <= now:
                at = waiting.pop(0)
                self.frame += 1
                pitch, roll, yaw = pose_fn(at)
                msg = PlatformCommand(frame=self.frame, pose=Pose(pitch=pitch, roll=roll, yaw=yaw), instance="study",
                                      algorithm="test", stamp_ns=self.clock.wall_ns() - (now - at))  # fmt: skip
                taken.append(Received(msg, self.KEY, now, 0))  # received when the step takes it
            inbox.put_queued("commands", taken)
            before, frames = self.safety.mode, len(self.link.frames)
            self.svc.step(now, inbox)
            self.steps.append((now, before, self.safety.mode, len(self.link.frames) - frames))

    def arm(self) -> None:
        """A steady 90 Hz stream of the level pose, arm, and follow it until ACTIVE."""
        level: PoseFn = lambda _t: (0.0, 0.0, 0.0)  # noqa: E731
        t = self.clock.now_ns()
        self.run([t + k * FRAME_NS for k in range(1, 100)], level, t + 1100 * MS)
        self.svc.control("arm", {}, self.clock.now_ns())
        for _ in range(20):
            t = self.clock.now_ns()
            self.run([t + k * FRAME_NS for k in range(1, 91)], level, t + 1000 * MS)
            if self.safety.mode is Mode.ACTIVE:
                return
        raise AssertionError(f"never active: {self.safety.mode}")


def test_the_service_on_its_shells_schedule_parks_within_the_watchdog_when_commands_stop() -> None:
    """While following, the service leaves its own ticks to the write slots (OWN_TICK_SLACK):
    every step then writes a frame, no two steps are more than 1.25 tick periods apart, and when
    the stream stops at a random moment the first park frame still leaves within the 100 ms
    watchdog of the last command taken (within R2's 120 ms of its arrival), and the seat parks."""
    rng = random.Random(5)
    for trial in range(6):
        shell = _Shell()
        shell.arm()
        t = shell.clock.now_ns()
        amp, hz = math.radians(rng.uniform(2, 6)), rng.uniform(0.2, 1.5)

        def pose(now_ns: int, amp: float = amp, hz: float = hz, start_ns: int = t) -> tuple[float, float, float]:
            w = 2 * math.pi * hz * (now_ns - start_ns) / 1e9
            amp *= min(1.0, (now_ns - start_ns) / 1e9)
            return (amp * math.sin(w) * 0.6, amp * math.cos(w) - amp, 0.0)

        arrivals = [t + k * FRAME_NS + rng.randrange(0, 3 * MS) for k in range(1, rng.randrange(30, 200))]
        following_from = len(shell.steps)
        shell.run(arrivals, pose, arrivals[-1] + 1)
        last_arrival = arrivals[-1]
        shell.run([], pose, last_arrival + 3500 * MS)

        following = [s for s in shell.steps[following_from:] if s[1] is Mode.ACTIVE and s[2] is Mode.ACTIVE]
        assert following and all(wrote == 1 for _t, _b, _a, wrote in following), trial  # no step between slots
        moving = [s[0] for s in shell.steps[following_from:] if s[1] in (Mode.ACTIVE, Mode.PARKING)]
        tick_ns = round(1e9 / shell.svc.p.tick_hz)
        assert max(b - a for a, b in itertools.pairwise(moving)) <= 1.25 * tick_ns, trial
        taken_at = next(now for now, _b, _a, wrote in shell.steps if now >= last_arrival and wrote)
        park = next(now for now, before, after, wrote in shell.steps if wrote and Mode.PARKING in (before, after))
        assert park - taken_at <= 100 * MS, (trial, (park - taken_at) / 1e6)
        assert park - last_arrival <= 120 * MS, (trial, (park - last_arrival) / 1e6)
        assert shell.safety.mode is Mode.PARKED, (trial, shell.safety.mode)
