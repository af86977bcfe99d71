"""Message contracts: round trips, validation of hostile payloads, schema snapshots."""

from __future__ import annotations

import contextlib
import dataclasses
import enum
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


def _example_value(tp: typing.Any, draw: st.DrawFn) -> typing.Any:
    """A valid value for one annotation, drawn independently of the validator under test."""
    if tp is float:
        return draw(st.floats(allow_nan=False, allow_infinity=False, width=64))
    if tp is int:
        return draw(st.integers(-(2**63), 2**63 - 1))
    if tp is bool:
        return draw(st.booleans())
    if tp is str:
        return draw(st.text(max_size=8))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return draw(st.sampled_from(list(tp)))
    if isinstance(tp, type) and issubclass(tp, Struct):
        return _example(tp, draw)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        return tuple(_example_value(a, draw) for a in args)
    if origin is list:
        return [_example_value(args[0], draw) for _ in range(draw(st.integers(0, 3)))]
    if origin is dict:
        keys = draw(st.lists(st.text(max_size=5), max_size=3, unique=True))
        return {k: _example_value(args[1], draw) for k in keys}
    if origin in (typing.Union, __import__("types").UnionType):
        inner = next(a for a in args if a is not type(None))
        return None if draw(st.booleans()) else _example_value(inner, draw)
    return draw(st.one_of(st.none(), st.integers(-100, 100), st.text(max_size=4)))  # JsonValue


def _example(cls: type[Struct], draw: st.DrawFn) -> Struct:
    hints = typing.get_type_hints(cls)
    return cls(**{f.name: _example_value(hints[f.name], draw) for f in dataclasses.fields(cls)})


@st.composite
def any_message(draw: st.DrawFn) -> Struct:
    return _example(draw(st.sampled_from(MESSAGE_TYPES)), draw)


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


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=20,
)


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
