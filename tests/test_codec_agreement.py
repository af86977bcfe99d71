"""The fast codec (msgspec) and the reference codec (msgpack + compiled checks) give the same answers.

The reference defines the contract; the fast path only exists to be cheaper on the frame path.
These properties hold the two together on valid messages, on mutated ones and on garbage.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import typing
from unittest import mock

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.common.messages import (
    MESSAGE_TYPES,
    DecodeError,
    PlatformCommand,
    PlatformState,
    Pose,
    VehicleState,
    base,
    decode,
    encode,
)
from drivesim.common.messages.base import Struct, decode_reference, encode_reference
from tests.support.message_strategies import any_message, example, json_like

FAST_TYPES = [cls for cls in MESSAGE_TYPES if cls._spec().fast]

# Values a confused publisher sends: the edges where msgspec and the reference could differ.
edge_values = st.sampled_from(
    [
        math.nan,
        math.inf,
        -math.inf,
        True,
        False,
        0,
        1,
        -1,
        1.0,
        0.5,
        2**63 - 1,
        2**64 - 1,
        -(2**63),
        "",
        "D",
        "active",
        b"D",
        [],
        [1, 2, 3],
        [1.0, 2.0, 3.0],
        [512, 512, 512],
        ["a"],
        {},
        {"a": 1},
        {"pitch": 0.0},
        None,
    ]
).map(copy.deepcopy)  # fmt: skip  (a fresh copy: the mutations below edit containers in place)


def _outcome(decoder: typing.Callable[..., Struct], cls: type[Struct], payload: bytes) -> tuple[str, typing.Any]:
    try:
        return "ok", _shape(decoder(cls, payload, "k"))
    except DecodeError as exc:
        return "error", str(exc)


def _shape(value: typing.Any) -> typing.Any:
    """The value with every leaf's type, so 1 and 1.0 (equal in Python) are told apart."""
    if dataclasses.is_dataclass(value):
        return (type(value), tuple((f.name, _shape(getattr(value, f.name))) for f in dataclasses.fields(value)))
    if isinstance(value, (list, tuple)):
        return (type(value), tuple(_shape(v) for v in value))
    if isinstance(value, dict):
        return (dict, tuple(sorted((k, _shape(v)) for k, v in value.items())))
    return (type(value), repr(value))


def _paths(mapping: dict[str, typing.Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in mapping.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out.extend(_paths(v, (*prefix, k)))
    return out


@st.composite
def mutated_payload(draw: st.DrawFn) -> tuple[type[Struct], bytes]:
    """A valid message of a fast type with one to three fields replaced, dropped or added."""
    cls = draw(st.sampled_from(FAST_TYPES))
    mapping = msgpack.unpackb(encode_reference(example(cls, draw)), raw=False)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(mapping)
        path = draw(st.sampled_from(paths)) if paths else ("x",)
        parent = mapping
        for k in path[:-1]:
            parent = parent[k] if isinstance(parent.get(k), dict) else parent
        action = draw(st.sampled_from(["edge", "any", "drop", "extra"]))
        if action == "drop":
            parent.pop(path[-1], None)
        elif action == "extra":
            parent[draw(st.text(max_size=6))] = draw(json_like)
        else:
            parent[path[-1]] = draw(edge_values if action == "edge" else json_like)
    return cls, msgpack.packb(mapping, use_bin_type=draw(st.booleans()))


@settings(max_examples=1500, deadline=None)
@given(mutated_payload())
def test_mutated_messages_get_the_same_answer_from_both_decoders(case: tuple[type[Struct], bytes]) -> None:
    cls, payload = case
    assert _outcome(decode, cls, payload) == _outcome(decode_reference, cls, payload)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(FAST_TYPES), st.binary(max_size=120) | json_like.map(msgpack.packb))
def test_garbage_gets_the_same_answer_from_both_decoders(cls: type[Struct], payload: bytes) -> None:
    assert _outcome(decode, cls, payload) == _outcome(decode_reference, cls, payload)


@settings(max_examples=500, deadline=None)
@given(any_message())
def test_the_fast_encoder_writes_the_reference_bytes(msg: Struct) -> None:
    assert encode(msg) == encode_reference(msg)


def test_numpy_floats_are_written_as_plain_floats() -> None:
    pose = Pose(pitch=np.float64(0.25), roll=np.float64(-0.5), yaw=0.0)
    assert encode(pose) == encode_reference(pose)
    assert decode(Pose, encode(pose)) == Pose(pitch=0.25, roll=-0.5, yaw=0.0)


def test_a_repeated_key_means_the_last_one_in_both() -> None:
    parts = [("pitch", 1.0), ("roll", 2.0), ("yaw", 3.0), ("pitch", math.inf)]
    payload = b"\x84" + b"".join(msgpack.packb(k) + msgpack.packb(v) for k, v in parts)
    assert _outcome(decode, Pose, payload) == _outcome(decode_reference, Pose, payload)
    with pytest.raises(DecodeError, match="'pitch' not finite"):
        decode(Pose, payload)


@settings(max_examples=50, deadline=None)
@given(st.sampled_from([VehicleState, PlatformCommand, PlatformState]), st.data())
def test_the_frame_path_types_decode_without_the_reference(cls: type[Struct], data: st.DataObject) -> None:
    payload = encode(example(cls, data.draw))
    expected = decode_reference(cls, payload)

    def refuse(*_: typing.Any) -> typing.NoReturn:
        raise AssertionError("the reference decoder ran for a valid frame-path message")

    with mock.patch.object(base, "decode_reference", refuse):
        got = decode(cls, payload)
    assert _shape(got) == _shape(expected)
