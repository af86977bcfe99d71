"""Each format's parser against packets packed from the specification's table (tests/telemetry/spec.py),
the sign checks of the reference, and arbitrary bytes (hypothesis): never anything but Malformed."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivesim.services.telemetry.formats import (
    BeamngAxes,
    Malformed,
    make_format,
    parse_beamng,
    parse_json,
    parse_outsim,
)
from tests.telemetry import spec

AXES = BeamngAxes()


def as_state(values: dict) -> object:
    from drivesim.common.messages import VehicleState
    from drivesim.services.telemetry.service import DEFAULTS

    return VehicleState(frame=0, **{**DEFAULTS, **values})


MOTION_CASES = [
    # pos, vel, acc, up, (roll, pitch, yaw), rates, rate accelerations
    ((1.5, -2.25, 0.5), (20.0, 3.0, 0.1), (0.4, -6.0, 0.2), (0.0, 0.0, 1.0), (0.0, 0.0, 0.3), (0.0, 0.0, 0.2),
     (0, 0, 0)),
    ((100.0, 50.0, 2.0), (-5.0, 12.0, 0.0), (-2.0, 1.0, -0.5), (0.05, -0.03, 0.998), (0.1, -0.05, 2.0),
     (0.01, 0.02, -0.4), (0.1, 0.1, 0.1)),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.1, 0.2, 0.97), (0.0, 0.0, -3.1), (0.0, 0.0, 0.0), (0, 0, 0)),
]  # fmt: skip


@pytest.mark.parametrize("case", MOTION_CASES)
def test_motionsim_matches_the_table_and_the_documented_frames(case: tuple) -> None:
    data = spec.motionsim(*case)
    assert len(data) == 88
    sample = parse_beamng(data, AXES)
    assert sample.motion and sample.order is None
    assert spec.mismatches(as_state(sample.values), spec.expect_motionsim(data)) == []


def test_motionsim_sign_checks() -> None:
    """Reference §1: hard braking → a_x < 0; a left turn → a_y > 0 (accX + = to the right)."""
    level = (0.0, 0.0, 1.0)
    braking = parse_beamng(spec.motionsim((0, 0, 0), (20, 0, 0), (0.0, -8.0, 0.0), level, (0, 0, 0), (0, 0, 0),
                                          (0, 0, 0)), AXES)  # fmt: skip
    assert braking.values["ax"] < 0 and braking.values["fx"] < 0
    left = parse_beamng(spec.motionsim((0, 0, 0), (20, 0, 0), (-3.0, 0.0, 0.0), level, (0, 0, 0), (0, 0, 0),
                                       (0, 0, 0)), AXES)  # fmt: skip
    assert left.values["ay"] > 0 and left.values["fy"] > 0
    at_rest = parse_beamng(spec.motionsim((0, 0, 0), (0, 0, 0), (0, 0, 0), level, (0, 0, 0), (0, 0, 0), (0, 0, 0)),
                           AXES)  # fmt: skip
    assert (at_rest.values["fx"], at_rest.values["fy"], at_rest.values["fz"]) == (0.0, 0.0, spec.G)
    # Nose up: the up vector leans back (against the heading, here east).
    nose_up = parse_beamng(spec.motionsim((0, 0, 0), (0, 0, 0), (0, 0, 0), (-0.1, 0.0, 0.995), (0, 0, 0), (0, 0, 0),
                                          (0, 0, 0)), AXES)  # fmt: skip
    assert nose_up.values["road_pitch"] > 0 and nose_up.values["fx"] > 0


def test_outgauge_scalars_and_gear_numbering() -> None:
    for gear_byte, want in ((0, -1), (1, 0), (2, 1), (6, 5), (-1, -1)):
        data = spec.outgauge(gear_byte, 3210.5, 0.25, 0.75)
        assert len(data) == 96
        sample = parse_beamng(data, AXES)
        assert not sample.motion
        assert sample.values["gear"] == want
        assert spec.mismatches(as_state(sample.values), spec.expect_outgauge(data)) == []
    with pytest.raises(Malformed, match="all-zero"):
        parse_beamng(bytes(96), AXES)


def test_beamng_refuses_other_magics_and_sizes() -> None:
    good = spec.motionsim(*MOTION_CASES[0])
    for bad in (b"BNG2" + good[4:], good[:-1], good + b"\0" * 88, bytes(88)):
        with pytest.raises(Malformed):
            parse_beamng(bad, AXES)


LFS_CASES = [
    # ang_vel, (heading, pitch, roll), acc, vel, pos (m)
    ((0.0, 0.0, 0.3), (0.0, 0.0, 0.0), (0.0, 5.0, 0.0), (0.0, 25.0, 0.0), (10.0, -20.0, 1.0)),
    ((0.01, -0.02, 0.2), (1.2, 0.05, -0.03), (-2.0, 3.0, 0.1), (-18.0, 7.0, 0.2), (-512.25, 1024.5, 3.0)),
    ((0.0, 0.0, -0.1), (-2.9, -0.1, 0.08), (1.0, -7.5, 0.0), (3.0, -20.0, -0.5), (0.0, 0.0, 0.0)),
]  # fmt: skip


@pytest.mark.parametrize("case", LFS_CASES)
@pytest.mark.parametrize("with_id", [False, True])
def test_outsim_pack_matches_the_table(case: tuple, with_id: bool) -> None:
    data = spec.outsim_pack(123456, *case) + (struct.pack("<i", 9) if with_id else b"")
    sample = parse_outsim(data, 0, with_id)
    assert sample.order == 123456 and sample.order_kind == "ms32"
    assert spec.mismatches(as_state(sample.values), spec.expect_outsim_pack(data)) == []


@pytest.mark.parametrize("opts", [0x8, 0xC, 0x1FF, 0xFF, 0x3D, 0x7D, 0x109])
def test_outsim_pack2_parts_in_their_order(opts: int) -> None:
    main = spec.outsim_main(*LFS_CASES[1])
    data = spec.outsim_pack2(opts, 777, main, inputs=(0.5, 0.25, -0.125, 0.0, 0.0), gear=4, engine_w=314.0,
                             distance=(120.5, 3301.25))  # fmt: skip
    sample = parse_outsim(data, opts, False)
    assert spec.mismatches(as_state(sample.values), spec.expect_outsim_pack2(data, opts)) == []
    assert (sample.order is not None) == bool(opts & 0x4)
    fmt = make_format("lfs", lfs_opts=opts)
    assert set(spec.expect_outsim_pack2(data, opts)) - {"sim_time"} <= set(fmt.provides)


def test_outsim_sign_checks() -> None:
    """Heading 0 faces +Y (north): forward speed shows as vx; a left turn (AngVel Z > 0) as yaw_rate > 0;
    acceleration to the car's left (−X at heading 0) as ay > 0; pitch + = nose up passes through."""
    s = parse_outsim(spec.outsim_pack(0, (0, 0, 0.2), (0.0, 0.05, 0.0), (-3.0, 0, 0), (0, 20.0, 0), (0, 0, 0)), 0,
                     False).values  # fmt: skip
    assert s["vx"] > 19.9 and abs(s["vy"]) < 1e-6
    assert s["yaw_rate"] > 0 and s["ay"] > 0 and s["road_pitch"] > 0
    assert math.isclose(s["heading"], math.pi / 2)


def test_outsim_refuses_wrong_length_and_header() -> None:
    main = spec.outsim_main(*LFS_CASES[0])
    with pytest.raises(Malformed):
        parse_outsim(spec.outsim_pack2(0x1FF, 1, main)[:-1], 0x1FF, False)
    with pytest.raises(Malformed, match="LFST"):
        parse_outsim(b"XXXX" + spec.outsim_pack2(0x1FF, 1, main)[4:], 0x1FF, False)


def test_json_fields_events_and_refusals() -> None:
    data = spec.json_packet(5, sim_time=1.5, ax=-3.25, ay=1.0, yaw_rate=0.1, gear=2, gear_selector="D", on_road=False)
    sample = parse_json(data)
    assert sample.order == 5 and sample.motion
    assert spec.mismatches(as_state(sample.values), spec.expect_json(data)) == []
    ev = parse_json(spec.json_packet(6, event={"kind": "lap", "lap": 2, "lap_time": 61.5}))
    assert ev.events[0]["kind"].value == "lap" and not ev.motion
    for bad in (b"[1]", b"{", b'{"ax": "fast"}', b'{"axx": 1}', b'{"ax": NaN}', b'{"ax": 1e999}', b'{"gear": 1.5}',
                b'{"on_road": 1}', b'{"gear_selector": "P"}', b'{"frame": 3}', b'{"packet_seq": -1}',
                b'{"event": {"kind": "boom"}}', b"\xff\xfe"):  # fmt: skip
        with pytest.raises(Malformed):
            parse_json(bad)


FORMATS = [make_format("beamng"), make_format("json"), make_format("lfs"), make_format("lfs", lfs_id=True)] + [
    make_format("lfs", lfs_opts=o) for o in (0x8, 0x1FF, 0xFF, 0x2F)
]


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(
    st.binary(max_size=400),
    st.sampled_from([88, 92, 96, 64, 68, 72, 280, 272]).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
    # Right sizes and magics with arbitrary contents (NaN, inf, denormals, zero vectors) reach the conversions.
    st.binary(min_size=84, max_size=84).map(lambda b: b"BNG1" + b),
    st.binary(min_size=88, max_size=88).map(lambda b: b[:4] + b"beam" + b[8:]),
    st.binary(min_size=276, max_size=276).map(lambda b: b"LFST" + b),
    st.lists(st.floats(width=32), min_size=21, max_size=21).map(lambda f: struct.pack("<4s21f", b"BNG1", *f)),
    st.lists(st.floats(width=32), min_size=18, max_size=18).map(  # a valid up vector, anything else
        lambda f: struct.pack("<4s21f", b"BNG1", *f[:9], 0.0, 0.0, 1.0, *f[9:])),
    st.lists(st.floats(width=32), min_size=12, max_size=12).map(  # OutSimPack, positions in range
        lambda f: struct.pack("<I12f3i", 1, *f, 1, 2, 3)),
))  # fmt: skip
def test_any_bytes_are_parsed_or_refused_as_malformed(data: bytes) -> None:
    for fmt in FORMATS:
        try:
            sample = fmt.parse(data)
        except Malformed:
            continue
        for v in sample.values.values():
            assert not isinstance(v, float) or math.isfinite(v)


@settings(max_examples=200, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.sampled_from(
                        ["ax", "gear", "on_road", "heading", "packet_seq", "event", "kind", "lap", "detail", "x"]), c,
                        max_size=5), max_leaves=12))  # fmt: skip
def test_any_json_value_is_parsed_or_refused(value: object) -> None:
    import json

    try:
        data = json.dumps(value).encode()
    except ValueError:
        return
    with contextlib.suppress(Malformed):
        parse_json(data)
