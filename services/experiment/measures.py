"""Driving-performance measures of one lap, from the vehicle states physics published in it. Pure.

The measures driving-simulator studies report beside the SSQ (the catalogue of operational
definitions is SAE J2944, 2015; the choices made here are stated with each):

- **SDLP**, the standard deviation of lateral position (Verster & Roth 2011, Int J Gen Med
  4:359–371): the sample standard deviation (n − 1) of the car centre's lateral offset from the
  centreline, over the lap's samples. (The reference line does not change an SD.)
- **Speed**: the mean and sample standard deviation of the speed over ground, over the same
  samples (physics publishes at a fixed rate, so these are time averages).
- **Lane exceedances**: the number of times the car's body leaves the lane the protocol drives
  in (its ``start.lane``; the study's left lane): an exceedance starts when a side of the body
  (centre ± half the body width) crosses a boundary of that lane, and ends when the body is
  wholly inside it again; one in progress when the lap starts counts once. With the time spent
  out of the lane.
- **Steering reversal rate** (Markkula & Engström 2006, "A steering wheel reversal rate metric
  for assessing effects of visual and cognitive secondary task load", 13th ITS World Congress;
  the method SAE J2944 standardises; checked against the authors' published MATLAB
  implementation): the steering-wheel angle is low-pass filtered (second-order Butterworth,
  0.6 Hz, run forwards and backwards so extremes are not delayed), its stationary points are
  found (the local extrema, and the first sample, as the reference implementation takes it: its
  derivative starts at zero; the last sample is not), and a reversal is counted each time the
  angle has moved by more than the gap from the last extreme the other way: upward and downward
  reversals are counted separately and added. The gap is 3°, the paper's recommendation with the
  0.6 Hz filter ("large" reversals, sensitive to visual load; it recommends 0.1° with a 2 Hz
  filter for cognitive load). The rate is per minute of the lap's samples (their number × the
  sample interval).

Samples: the states of a lap from its release to the frame that ended it, while the car is
neither held nor crashed. The steering-wheel angle is the road-wheel angle × the steering ratio
(physics applies exactly wheel / ratio, up to the wheel's end stops).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

REVERSAL_GAP_DEG = 3.0
REVERSAL_CUTOFF_HZ = 0.6
MEASURE_COLUMNS = (
    "sdlp_m",
    "speed_mean",
    "speed_sd",
    "lane_exceedances",
    "lane_exceedance_s",
    "steering_reversals",
    "steering_reversal_rate_per_min",
    "measured_s",
)


@dataclass(frozen=True)
class LaneGeometry:
    """Where the lane driven in is and how wide the car is (m; lateral offsets positive left)."""

    centre_offset: float
    lane_width: float
    body_width: float


def sample_sd(values: Sequence[float]) -> float | None:
    return statistics.stdev(values) if len(values) >= 2 else None


def _mean(values: Sequence[float]) -> float | None:
    return statistics.fmean(values) if values else None


def butterworth_lowpass(values: Sequence[float], sample_s: float, cutoff_hz: float) -> list[float]:
    """Second-order Butterworth low-pass (bilinear transform, prewarped), run forwards then
    backwards (zero phase). Each pass starts in the steady state of its first value."""
    if len(values) < 3 or cutoff_hz <= 0 or sample_s <= 0:
        return list(values)
    k = math.tan(math.pi * min(cutoff_hz * sample_s, 0.49))
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    b1 = 2.0 * b0
    a1 = 2.0 * (k * k - 1.0) * norm
    a2 = (1.0 - math.sqrt(2.0) * k + k * k) * norm

    def one_pass(xs: Sequence[float]) -> list[float]:
        x1 = x2 = y1 = y2 = xs[0]
        out = []
        for x in xs:
            y = b0 * x + b1 * x1 + b0 * x2 - a1 * y1 - a2 * y2
            x2, x1, y2, y1 = x1, x, y1, y
            out.append(y)
        return out

    return one_pass(one_pass(values)[::-1])[::-1]


def stationary_points(values: Sequence[float]) -> list[int]:
    """Indices of the stationary points: the first sample (the reference implementation's
    derivative starts at zero), then the local extrema, where the direction of change flips (a
    flat run counts once, at its first sample). The last sample is not one."""
    points: list[int] = [0] if len(values) > 1 else []
    direction = 0
    turn_at = 0  # where the current run of one direction (or a flat stretch after it) began
    for i in range(1, len(values)):
        step = values[i] - values[i - 1]
        if step == 0:
            continue
        d = 1 if step > 0 else -1
        if direction and d != direction:
            points.append(turn_at)
        if d != direction:
            direction = d
        turn_at = i
    return points


def count_reversals(angles_deg: Sequence[float], gap_deg: float = REVERSAL_GAP_DEG) -> int:
    """Markkula & Engström's count over the stationary points of an (already filtered) angle."""
    theta = [angles_deg[i] for i in stationary_points(angles_deg)]
    total = 0
    for sign in (1.0, -1.0):  # upward reversals, then downward ones
        k = 0
        for j in range(1, len(theta)):
            if sign * (theta[j] - theta[k]) > gap_deg:
                total += 1
                k = j
            elif sign * (theta[j] - theta[k]) < 0:
                k = j
    return total


def steering_reversals(
    wheel_deg: Sequence[float],
    sample_s: float,
    gap_deg: float = REVERSAL_GAP_DEG,
    cutoff_hz: float = REVERSAL_CUTOFF_HZ,
) -> int:
    return count_reversals(butterworth_lowpass(wheel_deg, sample_s, cutoff_hz), gap_deg)


def lane_exceedances(lateral: Sequence[float], lane: LaneGeometry) -> tuple[int, int]:
    """(exceedances, samples out of the lane)."""
    room = lane.lane_width / 2 - lane.body_width / 2  # how far the centre may stray from the lane's
    count = out_samples = 0
    was_out = False
    for y in lateral:
        out = abs(y - lane.centre_offset) > room
        if out:
            out_samples += 1
            if not was_out:
                count += 1
        was_out = out
    return count, out_samples


@dataclass
class LapTrace:
    """The samples of the lap being driven (see the module docstring for which count)."""

    lane: LaneGeometry
    steering_ratio: float
    sim_time: list[float] = field(default_factory=list)
    lateral: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    wheel_deg: list[float] = field(default_factory=list)

    def add(self, sim_time: float, lateral_offset: float, speed: float, road_wheel_angle: float) -> None:
        self.sim_time.append(sim_time)
        self.lateral.append(lateral_offset)
        self.speed.append(speed)
        self.wheel_deg.append(math.degrees(road_wheel_angle * self.steering_ratio))

    def sample_s(self) -> float:
        """The sample interval: the median step of simulated time (robust to a lost message)."""
        steps = [b - a for a, b in zip(self.sim_time, self.sim_time[1:], strict=False) if b > a]
        return statistics.median(steps) if steps else 0.0

    def measures(self) -> dict[str, Any]:
        dt = self.sample_s()
        n = len(self.sim_time)
        measured_s = n * dt
        exceedances, out_samples = lane_exceedances(self.lateral, self.lane)
        reversals = steering_reversals(self.wheel_deg, dt) if dt > 0 else 0
        return {
            "sdlp_m": _round(sample_sd(self.lateral), 4),
            "speed_mean": _round(_mean(self.speed), 3),
            "speed_sd": _round(sample_sd(self.speed), 3),
            "lane_exceedances": exceedances,
            "lane_exceedance_s": round(out_samples * dt, 3),
            "steering_reversals": reversals,
            "steering_reversal_rate_per_min": _round(reversals / (measured_s / 60.0) if measured_s > 0 else None, 3),
            "measured_s": round(measured_s, 3),
        }


def _round(v: float | None, digits: int) -> float | None:
    return None if v is None else round(v, digits)
