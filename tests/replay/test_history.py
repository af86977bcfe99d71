"""The behaviour history's verdicts (tests/replay/history.py) on the reference session and on
copies of it changed in one place: the same session, one parameter, one bit of one output."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from drivesim.common.messages import ParamChange, VehicleState, encode
from tests.replay import reference, stack
from tests.replay.history import touches_session, verdict
from tests.replay.reference import REFERENCE, Recording


@pytest.fixture(scope="module")
def recording() -> Recording:
    return reference.read(REFERENCE)


def test_the_same_session_is_the_same(recording: Recording) -> None:
    assert verdict(recording, reference.read(REFERENCE)).word == "same"


def test_a_new_parameter_alone_is_named_and_is_not_a_change_of_what_the_cores_do(recording: Recording) -> None:
    params = {svc: dict(table) for svc, table in recording.params.items()}
    params["platform/main"]["a_new_knob"] = 1
    records = list(recording.records)
    pos = next(i for i, r in enumerate(records) if r.key == stack.key_of("params", service="platform", instance="main"))
    published = records[pos].message()
    assert isinstance(published, ParamChange)
    with_knob = replace(published, params={**published.params, "a_new_knob": 1})
    records[pos] = replace(records[pos], payload=encode(with_knob))
    v = verdict(recording, replace(recording, params=params, records=records))
    assert (v.word, v.detail) == ("parameters only", "platform/main.a_new_knob")


def test_one_bit_of_one_output_differs(recording: Recording) -> None:
    records = list(recording.records)
    pos = [i for i, r in enumerate(records) if r.key == stack.VEHICLE_STATE][500]
    state = records[pos].message()
    assert isinstance(state, VehicleState)
    records[pos] = replace(records[pos], payload=encode(replace(state, vx=math.nextafter(state.vx, math.inf))))
    v = verdict(recording, replace(recording, records=records))
    assert v.word == "differs" and stack.VEHICLE_STATE in v.detail and "message 500" in v.detail


@pytest.mark.parametrize(
    ("files", "builds"),
    [
        (["docs/platform.md", "tests/platform/test_x.py"], False),
        (["README.md"], False),
        (["services/platform/core.py"], True),
        (["common/world/vehicle.py", "docs/x.md"], True),
        (["tests/replay/stack.py"], True),
        (["deploy/profiles/embedded.toml"], True),
    ],
)
def test_only_a_commit_that_touches_a_session_source_is_built(files: list[str], builds: bool) -> None:
    assert touches_session(files) is builds
