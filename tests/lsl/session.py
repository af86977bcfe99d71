"""A short scripted session's messages, as the experiment, physics and platform put them."""

from __future__ import annotations

from typing import Any

from drivesim.common.messages import (
    ExperimentPhaseKind,
    ExperimentState,
    PhysicsEvent,
    PhysicsEventKind,
    PlatformEvent,
    PlatformMode,
    SsqRecord,
)


def experiment_state(stamp_ns: int, **over: Any) -> ExperimentState:
    values: dict[str, Any] = dict(
        session="P01-s1", participant="P01", protocol="demo", phase="familiarise", kind=ExperimentPhaseKind.FAMILIARISE,
        step=0, steps=3, trial=0, trials=1, phase_elapsed_s=0.0, phase_duration_s=0.0, exposure_s=0.0, car="hold",
        platform="hold", waiting_for="", administration=1, ssq_item=0, fms_due=False, fms=-1, crashes=0, lap_times=[],
        warnings=0, stamp_ns=stamp_ns,
    )  # fmt: skip
    values.update(over)
    return ExperimentState(**values)


def ssq_record(stamp_ns: int) -> SsqRecord:
    return SsqRecord(
        session="P01-s1", participant="P01", protocol="demo", administration=1, label="lap 1", trial=1,
        ended_by="crash", after_crash=True, location="seated", exposure_s=70.0, lap_time=None, key_version="k",
        answers=[1] + [0] * 15, raw_nausea=1, raw_oculomotor=1, raw_disorientation=0, nausea=9.54, oculomotor=7.58,
        disorientation=0.0, total=7.48, stamp_ns=stamp_ns,
    )  # fmt: skip


def scripted_session(t0_ns: int, step_ns: int = 20_000_000) -> list[tuple[str, Any, str]]:
    """(inbox name, message, the marker it must give), in the order they happen."""
    t = [t0_ns + i * step_ns for i in range(8)]
    drive = dict(phase="lap 1", kind=ExperimentPhaseKind.DRIVE, step=1, trial=1)
    return [
        ("experiment", experiment_state(t[0]), "session start P01-s1 participant P01 protocol demo"),
        (
            "platform_events",
            PlatformEvent(from_mode=PlatformMode.PARKED, to_mode=PlatformMode.ARMING, reason="arm", stamp_ns=t[1]),
            "platform parked -> arming arm",
        ),
        ("experiment", experiment_state(t[2], **drive), "lap start 1"),
        ("experiment", experiment_state(t[3], **drive, fms=3), "fms 3 lap 1"),
        (
            "physics_events",
            PhysicsEvent(kind=PhysicsEventKind.CRASH, sim_time=70.0, lap=0, stamp_ns=t[4]),
            "crash lap 1",
        ),
        ("ssq", ssq_record(t[5]), "ssq 1 lap 1 total 7.48"),
        (
            "physics_events",
            PhysicsEvent(kind=PhysicsEventKind.LAP, sim_time=80.0, lap=1, lap_time=63.25, stamp_ns=t[6]),
            "lap end 1 time 63.250",
        ),
        (
            "experiment",
            experiment_state(t[7], phase="finished", kind=ExperimentPhaseKind.FINISHED, trial=1, fms=3),
            "session end P01-s1 finished",
        ),
    ]
