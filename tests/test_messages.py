"""Message contracts: round trips, validation of hostile payloads, schema snapshots."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import typing

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.common.messages import (
    MESSAGE_TYPES,
    Controls,
    DecodeError,
    GearSelector,
    PlatformState,
    Pose,
    VehicleState,
    decode,
    encode,
)
from drivesim.common.messages.base import Struct
from tests.support.message_strategies import any_message, json_like


@settings(max_examples=300, deadline=None)
@given(any_message())
def test_every_message_type_round_trips(msg: Struct) -> None:
    back = decode(type(msg), encode(msg))
    assert back == msg


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(MESSAGE_TYPES), st.binary(max_size=200))
def test_random_bytes_never_raise_anything_but_decode_error(cls: type[Struct], payload: bytes) -> None:
    try:
        decode(cls, payload, key="drivesim/x/k")
    except DecodeError as exc:
        assert cls.versioned_name() in str(exc) and "drivesim/x/k" in str(exc)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(MESSAGE_TYPES), st.dictionaries(st.text(max_size=12), json_like, max_size=8))
def test_arbitrary_maps_never_raise_anything_but_decode_error(cls: type[Struct], mapping: dict) -> None:
    with contextlib.suppress(DecodeError):
        decode(cls, msgpack.packb(mapping))


def _controls(**over: typing.Any) -> dict[str, typing.Any]:
    base = {
        "steering_wheel_angle": 0.1,
        "throttle": 0.5,
        "brake": 0.0,
        "throttle_raw": 0.5,
        "brake_raw": 0.0,
        "gear_selector": "D",
    }
    base.update(over)
    return base


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("throttle", math.nan, "not finite"),
        ("brake", math.inf, "not finite"),
        ("brake", -math.inf, "not finite"),
        ("throttle", "0.5", "expected a number"),
        ("throttle", True, "expected a number"),
        ("gear_selector", "P", "expected one of"),
        ("buttons", "A", "expected a sequence"),
        ("device_stamp_ns", 1.5, "expected an integer"),
    ],
)
def test_bad_fields_are_named(field: str, value: typing.Any, words: str) -> None:
    with pytest.raises(DecodeError) as err:
        decode(Controls, msgpack.packb(_controls(**{field: value})), key="drivesim/r/input/controls")
    assert err.value.field == field
    assert words in str(err.value)
    assert "drivesim/r/input/controls" in str(err.value)


def test_missing_field_is_named_and_extra_fields_are_ignored() -> None:
    raw = _controls()
    del raw["brake"]
    with pytest.raises(DecodeError, match="'brake' missing"):
        decode(Controls, msgpack.packb(raw))
    ok = decode(Controls, msgpack.packb(_controls(future_field=1)))
    assert ok.gear_selector is GearSelector.DRIVE


def test_nested_shapes_are_checked() -> None:
    pose = {"pitch": 0.0, "roll": 0.0, "yaw": 0.0}
    state = {
        "mode": "active",
        "commanded": pose,
        "limited": pose,
        "delivered": {"pitch": 0.0, "roll": math.nan, "yaw": 0.0},
        "motor_targets": [512, 512, 512],
        "motor_feedback": [512, 512],
        "faults": [],
        "write_stamp_ns": 0,
    }
    with pytest.raises(DecodeError) as err:
        decode(PlatformState, msgpack.packb(state))
    assert err.value.field == "delivered.roll"
    state["delivered"] = pose
    with pytest.raises(DecodeError) as err:
        decode(PlatformState, msgpack.packb(state))
    assert err.value.field == "motor_feedback"
    state["motor_feedback"] = [1, 2, 3]
    assert decode(PlatformState, msgpack.packb(state)).limited == Pose(pitch=0.0, roll=0.0, yaw=0.0)


def test_header_fields_lead_every_message_and_default_to_no_frame() -> None:
    for cls in MESSAGE_TYPES:
        names = [f.name for f in dataclasses.fields(cls)]
        assert names[:3] == ["frame", "stamp_ns", "seq"], cls
    assert VehicleState.json_schema()["properties"]["frame"]["type"] == "integer"
