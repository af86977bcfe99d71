"""Synthetic vehicle states and a driver loop for testing cueing algorithms without the bus."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from drivesim.common.messages import GearSelector, Pose, VehicleState
from drivesim.services.cueing.base import CueingAlgorithm, PlatformLimits, load_algorithm

DT = 1.0 / 90.0
ZERO_POSE = Pose(pitch=0.0, roll=0.0, yaw=0.0)


def vehicle_state(frame: int = 0, dt: float = DT, **fields: Any) -> VehicleState:
    """A level car at 20 m/s going straight, with ``fields`` overriding any value."""
    values: dict[str, Any] = {
        "frame": frame,
        "sim_time": frame * dt,
        "x": 0.0,
        "y": 0.0,
        "z": 0.0,
        "heading": 0.0,
        "vx": 20.0,
        "vy": 0.0,
        "ax": 0.0,
        "ay": 0.0,
        "az": 0.0,
        "fx": 0.0,
        "fy": 0.0,
        "fz": 9.80665,
        "yaw_rate": 0.0,
        "speed": 20.0,
        "gear": 3,
        "gear_selector": GearSelector.DRIVE,
        "engine_rpm": 2500.0,
        "road_pitch": 0.0,
        "road_roll": 0.0,
        "distance": 0.0,
        "lateral_offset": 0.0,
        "lane": 1,
        "lap": 0,
        "lap_time": 0.0,
        "on_road": True,
        "held": False,
        "crashed": False,
        "steer_angle": 0.0,
        "throttle": 0.0,
        "brake": 0.0,
    }
    values.update(fields)
    if "ay" in fields and "fy" not in fields:
        values["fy"] = values["ay"]
    if "ax" in fields and "fx" not in fields:
        values["fx"] = values["ax"] + 9.80665 * math.sin(values["road_pitch"])
    return VehicleState(**values)


def build(name: str, limits: PlatformLimits | None = None, **overrides: Any) -> CueingAlgorithm:
    cls = load_algorithm(name)
    params = cls.params_type.from_mapping(overrides, where=name)
    assert isinstance(params, cls.params_type)
    return cls(params, limits or PlatformLimits.from_degrees())


def drive(
    algo: CueingAlgorithm,
    signal: Callable[[float], dict[str, float]],
    duration_s: float,
    dt: float = DT,
    prime: bool = True,
) -> tuple[list[float], list[Pose]]:
    """Run ``algo`` on states built from ``signal(t)`` every ``dt``; returns times and poses."""
    if prime:
        algo.prime([vehicle_state(0, dt, **signal(0.0))], ZERO_POSE)
    times, poses = [], []
    for k in range(1, round(duration_s / dt) + 1):
        t = k * dt
        poses.append(algo.step(vehicle_state(k, dt, **signal(t)), dt))
        times.append(t)
    return times, poses


def fit_sine(times: Sequence[float], values: Sequence[float], omega: float) -> tuple[float, float]:
    """Amplitude and phase (rad) of the ``omega`` component of ``values`` over whole periods."""
    period = 2 * math.pi / omega
    n_periods = math.floor((times[-1] - times[0]) / period)
    start = times[-1] - n_periods * period
    pairs = [(t, v) for t, v in zip(times, values, strict=True) if t > start]
    n = len(pairs)
    s = sum(v * math.sin(omega * t) for t, v in pairs) * 2 / n
    c = sum(v * math.cos(omega * t) for t, v in pairs) * 2 / n
    return math.hypot(s, c), math.atan2(c, s)


def degrees(x: float) -> float:
    return math.degrees(x)
