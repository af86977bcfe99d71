"""R2, setpoint-loss failsafe, as the reference states it: the stream of valid setpoints stops
(at a random moment, with the seat moving), and the first park frame must leave within 120 ms
of the last valid one (max, not mean; the core's own bound is the 100 ms watchdog, judged one
write slot ahead), park at ≤ 10°/s and ≤ 20°/s² in real time once the seat's own motion has been
braked within the envelope's limits, and reach the park pose ± 0.5° within 3 s.

The core runs as the shell runs it (commands, own 5 ms ticks, write-slot wake-ups) with an ideal
plant. CI runs 15 stops; the reference's 1000 are a by-hand run: DRIVESIM_R2_TRIALS=1000 with
--timeout=0 and -s (about 2 s of CPU a stop; progress every 50)."""

from __future__ import annotations

import math
import os
import random

from drivesim.services.platform.core import Mode
from drivesim.services.platform.kinematics import SeatPose, counts_to_pose
from tests.platform.platform_sim import MS, Drive, real_time_violations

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
