"""The few statistics the report needs. Pure.

- Mean ± SD: the sample standard deviation (n − 1), as a paper's "mean = 3.44, std = 0.94" is
  usually meant; no SD for one value.
- The least-squares line of y over x.
- A trend per trial with its 95 % confidence interval over participants: each participant's
  least-squares slope of the SSQ total over the lap number, then the mean of those slopes ±
  t(0.975, N − 1) · SD / √N (a two-stage, summary-statistics analysis of repeated measures: a
  participant's laps are not independent of each other, the participants are). With every lap of
  every participant present, the mean of the slopes is the slope of the mean curve.
- Student's t quantile: exact published values for 1..9 degrees of freedom, the Cornish–Fisher
  expansion about the normal quantile beyond (within 1e-5 there; Abramowitz & Stegun 26.7.5).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

# t(0.975, df) for df = 1..9 (any table of Student's t, e.g. Abramowitz & Stegun table 26.10).
_T975 = (12.706205, 4.302653, 3.182446, 2.776445, 2.570582, 2.446912, 2.364624, 2.306004, 2.262157)


@dataclass(frozen=True)
class MeanSd:
    mean: float | None
    sd: float | None
    n: int

    def text(self, digits: int = 2, unit: str = "") -> str:
        if self.mean is None:
            return "–"
        sd = "" if self.sd is None else f" ± {self.sd:.{digits}f}"
        return f"{self.mean:.{digits}f}{sd}{unit} (n = {self.n})"


def mean_sd(values: Sequence[float]) -> MeanSd:
    if not values:
        return MeanSd(None, None, 0)
    return MeanSd(statistics.fmean(values), statistics.stdev(values) if len(values) >= 2 else None, len(values))


def t975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom (two-sided 95 %)."""
    if df < 1:
        raise ValueError("t needs at least one degree of freedom")
    if df <= len(_T975):
        return _T975[df - 1]
    z = statistics.NormalDist().inv_cdf(0.975)
    v = float(df)
    return (
        z
        + (z**3 + z) / (4 * v)
        + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * v**2)
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * v**3)
        + (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / (92160 * v**4)
    )


def least_squares(points: Sequence[tuple[float, float]]) -> tuple[float, float] | None:
    """(slope, intercept) of the least-squares line; None for fewer than two distinct x."""
    if len(points) < 2:
        return None
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    if sxx == 0:
        return None
    slope = sum((x - mx) * (y - my) for x, y in points) / sxx
    return slope, my - slope * mx


@dataclass(frozen=True)
class Trend:
    slope: float | None  # mean of the participants' slopes
    low: float | None  # 95 % confidence interval (None with fewer than two participants)
    high: float | None
    n: int  # participants with a slope


def trend_over_participants(slopes: Sequence[float]) -> Trend:
    if not slopes:
        return Trend(None, None, None, 0)
    m = statistics.fmean(slopes)
    if len(slopes) < 2:
        return Trend(m, None, None, 1)
    half = t975(len(slopes) - 1) * statistics.stdev(slopes) / math.sqrt(len(slopes))
    return Trend(m, m - half, m + half, len(slopes))
