"""The experiment's phase and its questionnaire administrations (the SSQ)."""

from __future__ import annotations

import enum

from drivesim.common.messages.base import Message, doc, message_type


class ExperimentPhaseKind(enum.Enum):
    IDLE = "idle"  # no session yet
    QUESTIONNAIRE = "questionnaire"  # an SSQ in the simulator (baseline, after a lap)
    FAMILIARISE = "familiarise"
    DRIVE = "drive"
    BREAK = "break"
    POST_EXPOSURE = "post_exposure"
    FINISHED = "finished"
    ABORTED = "aborted"


@message_type
class ExperimentState(Message):
    """Where the session is in its protocol; published on change and once a second."""

    session: str = doc("session id, e.g. 'P01-s1'; '' before a session starts")
    participant: str = doc("participant code")
    protocol: str = doc("protocol name")
    phase: str = doc("name of the current step, e.g. 'familiarise', 'lap 3', 'ssq after lap 3'")
    kind: ExperimentPhaseKind = doc("kind of the current step")
    step: int = doc("index of the current step in the expanded protocol, from 0")
    steps: int = doc("number of steps in the expanded protocol")
    trial: int = doc("current or last lap (trial) number, from 1; 0 before the first")
    trials: int = doc("laps (trials) the protocol drives")
    phase_elapsed_s: float = doc("time in the current step, s")
    phase_duration_s: float = doc("planned length of the current step, s; 0 = until an event or the operator")
    exposure_s: float = doc("time exposed to the simulator so far, s (kept across a restart)")
    car: str = doc("what the car does now: hold, drive or park")
    platform: str = doc("what the protocol asks of the platform now: hold, drive or park (see platform_mode)")
    waiting_for: str = doc("what the operator is asked for: '', 'ssq', 'continue'")
    administration: int = doc("number of the SSQ being taken (or the next one), from 1")
    ssq_item: int = doc("next SSQ item to ask, 1..16; 0 when no questionnaire is open")
    fms_due: bool = doc("a Fast Motion Sickness rating (0..20) is due")
    fms: int = doc("the latest Fast Motion Sickness rating, 0..20; -1 before the first")
    crashes: int = doc("crashes so far")
    lap_times: list[float] = doc("times of the completed laps, s, in order")
    warnings: int = doc("commands to other services that failed or were refused")
    platform_mode: str = doc(
        "the platform's actual mode from its state and events (active, parked, ...); '' when none heard for 2 s",
        default="",
    )
    platform_reason: str = doc("reason code of the platform's last transition (e.g. watchdog)", default="")
    platform_alert: str = doc(
        "set when the platform stopped the seat by itself while the protocol wants it armed, e.g. "
        "'SEAT PARKED (watchdog) — re-arm to continue'; never re-armed automatically",
        default="",
    )


@message_type
class SsqRecord(Message):
    """One completed Simulator Sickness Questionnaire: raw answers and the scores derived from them."""

    session: str = doc("session id")
    participant: str = doc("participant code")
    protocol: str = doc("protocol name")
    administration: int = doc("number of this SSQ in the session, from 1")
    label: str = doc("which one: 'baseline', 'lap 3', 'post', ...")
    trial: int = doc("lap (trial) it follows; 0 when it follows none")
    ended_by: str = doc("how that lap ended: lap, crash, time, exposure; '' when it follows none")
    after_crash: bool = doc("taken at once after a crash")
    location: str = doc("where it was answered: seated (in the simulator) or standing (outside)")
    exposure_s: float = doc("time exposed to the simulator when it was completed, s")
    lap_time: float | None = doc("time of the lap it follows, s; None when none was completed")
    key_version: str = doc("the item key and weights used to score it")
    answers: list[int] = doc("ratings of the 16 symptoms in key order, 0 none .. 3 severe")
    raw_nausea: int = doc("raw sum of the nausea items")
    raw_oculomotor: int = doc("raw sum of the oculomotor items")
    raw_disorientation: int = doc("raw sum of the disorientation items")
    nausea: float = doc("nausea score, 9.54 × raw sum")
    oculomotor: float = doc("oculomotor score, 7.58 × raw sum")
    disorientation: float = doc("disorientation score, 13.92 × raw sum")
    total: float = doc("total score, 3.74 × (sum of the three raw sums)")
