"""Hypothesis strategies for valid messages and for hostile payloads, built from the annotations."""

from __future__ import annotations

import dataclasses
import enum
import types
import typing

from hypothesis import strategies as st

from drivesim.common.messages import MESSAGE_TYPES
from drivesim.common.messages.base import Struct

# A @composite's draw or a DataObject's draw.
Draw = typing.Callable[..., typing.Any]


def example_value(tp: typing.Any, draw: Draw) -> typing.Any:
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
        return example(tp, draw)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple:
        return tuple(example_value(a, draw) for a in args)
    if origin is list:
        return [example_value(args[0], draw) for _ in range(draw(st.integers(0, 3)))]
    if origin is dict:
        keys = draw(st.lists(st.text(max_size=5), max_size=3, unique=True))
        return {k: example_value(args[1], draw) for k in keys}
    if origin in (typing.Union, types.UnionType):
        inner = next(a for a in args if a is not type(None))
        return None if draw(st.booleans()) else example_value(inner, draw)
    return draw(st.one_of(st.none(), st.integers(-100, 100), st.text(max_size=4)))  # JsonValue


def example(cls: type[Struct], draw: Draw) -> Struct:
    hints = typing.get_type_hints(cls)
    return cls(**{f.name: example_value(hints[f.name], draw) for f in dataclasses.fields(cls)})


@st.composite
def any_message(draw: st.DrawFn) -> Struct:
    return example(draw(st.sampled_from(MESSAGE_TYPES)), draw)


# Any msgpack value: what a hostile or buggy publisher could put in a field.
json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=20,
)
