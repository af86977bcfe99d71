"""The fidelity metrics on synthetic signals whose delay, gain, sign and false cues are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivesim.services.cueing.analysis import (
    GRAVITY,
    Signals,
    Thresholds,
    analyze,
    axis_metrics,
    count_events,
    estimate_delay,
    false_cue_masks,
    fit_gain,
    lagged_correlation,
    merge_runs,
    naad,
    pearson,
    rate,
    rendered_specific_force,
    resample,
    rmse,
    runs,
    side_by_side,
    tilt_equivalent,
)

DT = 0.01  # 100 Hz


def smooth_noise(seconds: float, seed: int, corner_hz: float = 0.5) -> np.ndarray:
    """Band-limited noise (moving average of white noise), unit standard deviation."""
    rng = np.random.default_rng(seed)
    n = round(seconds / DT)
    width = round(1.0 / (corner_hz * DT))
    raw = rng.standard_normal(n + 2 * width)
    x = np.convolve(raw, np.ones(width) / width, mode="same")[width:-width]
    x = np.convolve(x, np.ones(width) / width, mode="same")
    return (x - x.mean()) / x.std()


def delayed(x: np.ndarray, seconds: float) -> np.ndarray:
    """x(t − seconds), the first samples held at x(0)."""
    k = round(seconds / DT)
    return np.concatenate((np.full(k, x[0]), x[: len(x) - k])) if k > 0 else x.copy()


def test_tilt_equivalent_is_asin_of_f_over_g_and_inverts_rendered_specific_force() -> None:
    assert tilt_equivalent(GRAVITY * math.sin(0.1)) == pytest.approx(0.1)
    assert tilt_equivalent(-2 * GRAVITY) == pytest.approx(-math.pi / 2)  # clipped
    tilts = np.linspace(-0.3, 0.3, 13)
    np.testing.assert_allclose(tilt_equivalent(rendered_specific_force(tilts)), tilts)
    assert Thresholds().tilt_deg == pytest.approx(0.993, abs=1e-3)  # 0.17 m/s²


def test_resample_interpolates_inside_and_is_nan_outside() -> None:
    grid = np.array([-1.0, 0.0, 0.5, 1.0, 2.0])
    out = resample([1.0, 0.0], [10.0, 0.0], grid)  # unsorted input
    assert np.isnan(out[0]) and np.isnan(out[-1])
    np.testing.assert_allclose(out[1:4], [0.0, 5.0, 10.0])


def test_rate_recovers_a_ramp_and_smooths_quantisation() -> None:
    t = np.arange(0, 5, DT)
    ramp = 2.0 * t  # deg, 2 deg/s
    np.testing.assert_allclose(rate(ramp, DT)[20:-20], 2.0)
    quantised = np.round(ramp / 0.1) * 0.1  # 0.1° steps, like encoder counts
    assert np.max(np.abs(rate(quantised, DT, 0.2)[20:-20] - 2.0)) < 0.3
    assert np.max(np.abs(np.gradient(quantised, DT) - 2.0)) > 3.0  # what the smoothing avoids


def test_delay_gain_and_correlation_recovered_from_a_delayed_scaled_cue() -> None:
    ref = smooth_noise(60, seed=1)
    cue = 0.4 * delayed(ref, 0.080)
    delay_s, r_at = estimate_delay(ref, cue, DT, max_lag_s=1.0)
    assert delay_s * 1000 == pytest.approx(80.0, abs=2.0)
    assert r_at == pytest.approx(1.0, abs=1e-3)
    m = axis_metrics("pitch", ref, cue, DT, threshold=0.2)
    assert m.delay_ms == pytest.approx(80.0, abs=2.0)
    assert m.gain == pytest.approx(0.4, rel=0.01)
    assert 0.8 < m.correlation < m.correlation_at_delay  # the delay costs correlation at zero lag
    assert m.rmse == pytest.approx(rmse(ref, cue))


def test_a_sign_flip_keeps_the_delay_and_turns_gain_and_correlation_negative() -> None:
    ref = smooth_noise(60, seed=2)
    cue = -0.5 * delayed(ref, 0.080)
    m = axis_metrics("roll", ref, cue, DT, threshold=0.2)
    assert m.delay_ms == pytest.approx(80.0, abs=2.0)
    assert m.gain == pytest.approx(-0.5, rel=0.01)
    assert m.correlation_at_delay == pytest.approx(-1.0, abs=1e-3) and m.correlation < -0.8
    # Opposite signs wherever both are above threshold: most of the time is wrong-sign.
    assert m.false_cues["wrong_sign"].fraction > 0.5 and m.false_cues["wrong_sign"].events > 5


def test_a_cue_that_leads_has_a_negative_delay_and_subsample_delays_are_interpolated() -> None:
    ref = smooth_noise(60, seed=3)
    t = np.arange(len(ref)) * DT
    lead = np.interp(t + 0.125, t, ref)  # 125 ms early, between two samples
    delay_s, _ = estimate_delay(ref, lead, DT, max_lag_s=0.5)
    assert delay_s * 1000 == pytest.approx(-125.0, abs=3.0)


def test_lagged_correlation_is_normalised_per_lag() -> None:
    ref = smooth_noise(30, seed=4)
    lags, r = lagged_correlation(ref, delayed(ref, 0.2), 50)
    assert lags[0] == -50 and lags[-1] == 50
    assert np.nanmax(np.abs(r)) <= 1.0 + 1e-12
    assert lags[int(np.nanargmax(r))] == 20


def test_nan_samples_are_left_out() -> None:
    ref = smooth_noise(30, seed=5)
    cue = 0.5 * ref.copy()
    cue[:500] = np.nan
    assert pearson(ref, cue) == pytest.approx(1.0)
    assert fit_gain(ref, cue) == pytest.approx(0.5)
    m = axis_metrics("pitch", ref, cue, DT, threshold=0.1)
    assert m.seconds == pytest.approx(25.0) and m.delay_ms == pytest.approx(0.0, abs=1.0)
    assert math.isnan(pearson(np.ones(10), np.arange(10.0)))  # constant: undefined, not 0


def test_naad_normalises_by_the_reference_range() -> None:
    ref = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    assert naad(ref, ref + 0.4) == pytest.approx(0.1)


def test_runs_and_event_counting_with_a_minimum_duration() -> None:
    mask = np.zeros(100, dtype=bool)
    mask[5:8] = True  # 30 ms: too short to be an event, still counted in seconds
    mask[20:40] = True  # 200 ms
    mask[90:] = True  # 100 ms, at the end
    assert runs(mask) == [(5, 8), (20, 40), (90, 100)]
    valid = np.ones(100, dtype=bool)
    ev = count_events(mask, DT, 0.1, valid)
    assert ev.events == 2 and ev.seconds == pytest.approx(0.33) and ev.fraction == pytest.approx(0.33)
    valid[:50] = False
    ev = count_events(mask, DT, 0.1, valid)
    assert ev.events == 1 and ev.seconds == pytest.approx(0.10) and ev.fraction == pytest.approx(0.2)
    # A cue chattering about the threshold (on 40 ms, off 20 ms, for 0.6 s) is one event.
    chatter = np.zeros(100, dtype=bool)
    for start in range(10, 70, 6):
        chatter[start : start + 4] = True
    ev = count_events(chatter, DT, 0.1, np.ones(100, dtype=bool))
    assert len(runs(chatter)) == 10 and ev.events == 1 and ev.seconds == pytest.approx(0.4)
    assert merge_runs([(0, 2), (5, 9), (30, 31)], 10) == [(0, 9), (30, 31)]


def test_false_cue_classes_on_constructed_cases() -> None:
    th = 1.0
    #               both on, same | wrong sign | cue only | ref only | both below | NaN
    ref = np.array([2.0, -2.0, 2.0, -2.0, 0.5, -0.5, 3.0, -3.0, 0.2, 0.9, np.nan])
    cue = np.array([1.5, -1.5, -1.5, 1.5, 2.0, -2.0, 0.5, 0.0, -0.2, 0.8, 5.0])
    masks = false_cue_masks(ref, cue, th)
    assert set(masks) == {"wrong_sign", "spurious", "missing"}
    assert np.flatnonzero(masks["wrong_sign"]).tolist() == [2, 3]
    assert np.flatnonzero(masks["spurious"]).tolist() == [4, 5]
    assert np.flatnonzero(masks["missing"]).tolist() == [6, 7]


def test_tilt_rate_false_cue_counts_only_rotation_beyond_the_cars_own() -> None:
    t = np.arange(0, 10, DT)
    # A tilt that ramps at 5 deg/s for 1 s (felt as rotation), then at 2 deg/s for 2 s (not felt).
    cue = np.interp(t, [0, 2, 3, 5, 7, 10], [0, 0, 5, 5, 9, 9])
    ref = np.full_like(t, 5.0)
    m = axis_metrics("pitch", ref, cue, DT, threshold=1.0, vehicle_rate=np.zeros_like(t), tilt_rate_threshold=3.0)
    tilt = m.false_cues["tilt_rate"]
    assert tilt.events == 1 and tilt.seconds == pytest.approx(1.0, abs=0.15)
    assert m.cue_rate_peak == pytest.approx(5.0, rel=0.02)
    # The same seat motion while the car itself pitches at 5 deg/s (a grade change) is not false.
    own = np.where((t >= 2) & (t < 3), 5.0, 0.0)
    m2 = axis_metrics("pitch", ref, cue, DT, threshold=1.0, vehicle_rate=own, tilt_rate_threshold=3.0)
    assert m2.false_cues["tilt_rate"].seconds < 0.15  # only the smoothed corners remain
    yaw = axis_metrics("yaw", ref, cue, DT, threshold=1.5, unit="deg/s")
    assert "tilt_rate" not in yaw.false_cues


def integral(x: np.ndarray) -> np.ndarray:
    """Trapezoidal running integral (centred: its derivative is x at the same sample)."""
    return np.concatenate(([0.0], np.cumsum((x[1:] + x[:-1]) / 2.0) * DT))


def _signals(seconds: float = 40.0) -> tuple[Signals, np.ndarray]:
    t = np.arange(0, seconds, DT)
    fx = 1.5 * smooth_noise(seconds, seed=10)  # m/s²
    fy = 2.0 * smooth_noise(seconds, seed=11)
    r = 0.1 * smooth_noise(seconds, seed=12)  # rad/s
    theta, phi = tilt_equivalent(fx), tilt_equivalent(fy)
    good = (0.5 * delayed(theta, 0.02), 0.5 * delayed(phi, 0.02), integral(0.5 * delayed(r, 0.02)))
    late = (0.5 * delayed(theta, 0.3), -0.5 * delayed(phi, 0.3), integral(0.2 * delayed(r, 0.3)))
    zeros = np.zeros_like(t)
    s = Signals(t, DT, fx, fy, r, zeros, zeros, {"command:good": good, "command:late": late})
    return s, t


def test_analyze_maps_specific_force_to_g_equivalent_tilt_and_yaw_angle_to_rate() -> None:
    s, _ = _signals()
    res = analyze(s, max_lag_s=1.0)
    good, late = res["command:good"], res["command:late"]
    for axis in ("pitch", "roll", "yaw"):
        assert good[axis].delay_ms == pytest.approx(20.0, abs=3.0), axis
        assert late[axis].delay_ms == pytest.approx(300.0, abs=5.0), axis
    assert good["pitch"].gain == pytest.approx(0.5, rel=0.02) and good["pitch"].unit == "deg"
    assert good["yaw"].gain == pytest.approx(0.5, rel=0.05) and good["yaw"].unit == "deg/s"
    assert late["roll"].gain == pytest.approx(-0.5, rel=0.02)
    assert late["yaw"].gain == pytest.approx(0.2, rel=0.05)


def test_side_by_side_lists_each_instance_and_picks_the_best() -> None:
    s, _ = _signals()
    res = analyze(s, max_lag_s=1.0)
    table = side_by_side({"good": res["command:good"], "late": res["command:late"]}, ["good", "late"])
    assert table["instances"] == ["good", "late"]
    rows = {(r["axis"], r["metric"]): r for r in table["rows"]}
    assert rows[("pitch", "correlation")]["best"] == "good"
    assert rows[("roll", "delay_ms")]["best"] == "good"
    assert rows[("roll", "false_cues.wrong_sign.events")]["best"] == "good"
    assert rows[("roll", "false_cues.wrong_sign.events")]["values"]["late"] > 0
    assert rows[("yaw", "gain")]["best"] == ""  # gains are a design choice
    assert ("yaw", "false_cues.tilt_rate.events") not in rows
    assert {r["axis"] for r in table["rows"]} == {"pitch", "roll", "yaw"}
