"""Process replay of the reference session: which service is fed which recorded keys, and which of
its outputs are compared (see docs/recording.md, "Process replay")."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.replay import reference, stack
from tests.replay.compare import Report, compare
from tests.replay.reference import Recording
from tests.replay.stack import Overrides, Record


@dataclass(frozen=True)
class Replayed:
    """One service under replay: what it is fed (docs only) and which of its keys are compared."""

    name: str  # "service/instance", as in the drivesim.params metadata
    fed: tuple[str, ...]
    compared: tuple[str, ...]
    run: Callable[[Recording, Overrides | None], list[Record]]


SERVICES: tuple[Replayed, ...] = (
    Replayed(
        "physics/main", (stack.CONTROLS,), (stack.VEHICLE_STATE, stack.PHYSICS_EVENTS),
        lambda rec, o: stack.replay_physics(rec.records, rec.params, o),
    ),
    Replayed(
        "cueing/study", (stack.VEHICLE_STATE, stack.PLATFORM_STATE), (stack.COMMAND,),
        lambda rec, o: stack.replay_cueing(rec.records, rec.params, o),
    ),
    Replayed(
        "platform/main", (stack.COMMAND, stack.VEHICLE_STATE), (stack.PLATFORM_STATE, stack.PLATFORM_EVENTS),
        lambda rec, o: stack.replay_platform(rec.records, rec.params, rec.arm_ns, o),
    ),
    Replayed(
        "input/main", (stack.VEHICLE_STATE,), (stack.CONTROLS, stack.WHEEL_FEEDBACK),
        lambda rec, o: stack.replay_input(rec.records, rec.params, o),
    ),
)  # fmt: skip


def replay(recording: Recording, only: str | None = None, overrides: Overrides | None = None) -> Report:
    """Replay every service (or ``only`` one, by service name) and compare with the recording.

    ``overrides``: "service/instance" → parameters set on top of the recorded ones.
    """
    report = Report()
    for service in SERVICES:
        if only is not None and service.name.split("/")[0] != only:
            continue
        part = compare(recording.records, service.run(recording, overrides), service.compared)
        report.diffs += part.diffs
        report.compared.update(part.compared)
    return report


def make_reference(
    path: Path,
    params: Mapping[str, Mapping[str, Any]] = stack.SESSION_PARAMS,
    duration_s: float = stack.DURATION_S,
    arm_s: float = stack.ARM_S,
) -> Path:
    """Record the session in lockstep and write it as the reference MCAP at ``path``."""
    records = stack.record_session(params, duration_s, arm_s)
    scenario = {"duration_s": str(duration_s), "arm_s": str(arm_s), "generator": "python -m tests.replay.regenerate"}
    arm_ns = round(arm_s * stack.NS_PER_S)
    return reference.write(path, records, stack.full_params(params), arm_ns, scenario)
