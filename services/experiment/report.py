"""The study's analysis: the paper's results computed for this study's sessions and put beside
the paper's figures; SSQ total per lap per participant, the mean, the trend per trial with its
confidence interval, and a figure like the paper's Figure 6 ("Total score of SSQ for each
participant and on average"); the driving measures of each lap (measures.py).

Beside the paper (Pak & Maoz, ../shared/seed): lap time mean ± SD over every lap driven (a lap
that ended in a crash counts with the time it was driven: from its start to the crash), total
exposure mean ± SD over the sessions (the exposure clock at the session's end: familiarisation,
laps and the SSQs taken seated), the SSQ trend per trial (stats.py: the mean of the
participants' slopes with its 95 % CI), crashes per participant (per session), and the participants' age, sex and
driving experience when the session files give them. Sessions whose answers were simulated
(``drivesim experiment simulate``) say so in every table.

The trend is the least-squares slope of the total score over the lap number (the paper reports
+1.44 per trial for the mean of its six participants). Read from the session logs (the truth);
when a lap was driven twice (``on_crash = "repeat"``) its last SSQ counts. A lap in which a crash
happened (physics: ``barrier``, ``off_road``; or marked by the operator) is marked, in the table
(✗ and a list of the crash laps with their causes) and in the figure (a red cross).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivesim.services.experiment import stats
from drivesim.services.experiment.results import LOG, crash_cause, find_sessions, read_log, summarise, write_atomic

# The paper's results (Pak & Maoz, "Compact 3 DOF Driving Simulator using Immersive VR").
STUDY_SLOPE = 1.44  # SSQ total per trial ("on average, a trend of 1.44 total score increase per trial")
PAPER_PARTICIPANTS = 6
PAPER_LAP_MIN = (3.44, 0.94)  # lap time, mean and SD, minutes
PAPER_EXPOSURE_MIN = (27.04, 2.70)  # total time over the 6 laps, mean and SD, minutes
PAPER_AGE = (24.5, 2.14)  # years
PAPER_SEX = {"female": 5, "male": 1}
FIGURE = "ssq_total_per_lap.png"
SUMMARY = "report.md"
CRASH_MARK = "✗"


@dataclass
class Series:
    """One session's SSQ totals."""

    label: str  # the participant (with the session when a participant has several)
    session: str
    totals: dict[int, float] = field(default_factory=dict)  # lap -> total
    baseline: float | None = None
    post: float | None = None
    status: str = ""
    crashes: dict[int, list[str]] = field(default_factory=dict)  # lap -> causes of its crashes, in order
    participant: str = ""
    trial_s: dict[int, float] = field(default_factory=dict)  # lap -> how long it was driven (its last try)
    exposure_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)  # age, sex, driving_experience_years, as given
    synthetic: bool = False
    measures: dict[int, dict[str, Any]] = field(default_factory=dict)  # lap -> its driving measures

    @property
    def slope(self) -> float | None:
        return least_squares_slope(sorted(self.totals.items()))

    @property
    def crash_count(self) -> int:
        return sum(len(c) for c in self.crashes.values())


def least_squares_slope(points: list[tuple[int, float]] | list[tuple[float, float]]) -> float | None:
    line = stats.least_squares(points)
    return None if line is None else line[0]


def trial_durations(records: list[dict[str, Any]]) -> dict[int, float]:
    """Lap -> its time: the lap time of a lap that reached the line, else the session time from
    the lap's start to its end (a crash, the time or exposure limit). A lap driven again counts
    with its last try, like its SSQ."""
    started: dict[int, float] = {}
    out: dict[int, float] = {}
    for r in records:
        if r.get("type") == "phase" and r.get("kind") == "drive":
            started[int(r["trial"])] = float(r["session_s"])
        elif r.get("type") == "trial_end":
            trial = int(r["trial"])
            if r.get("lap_time") is not None:
                out[trial] = float(r["lap_time"])
            elif trial in started:
                out[trial] = float(r["session_s"]) - started[trial]
    return out


def load_series(root: Path) -> list[Series]:
    series: list[Series] = []
    for folder in find_sessions(root):
        records = read_log(folder / LOG)
        summary = summarise(records)
        participant = summary["participant"] or folder.parent.name
        s = Series(
            participant,
            summary["session"],
            status=summary["status"],
            participant=participant,
            trial_s=trial_durations(records),
            exposure_s=float(summary["exposure_s"]),
            info=dict(summary["participant_info"]),
            synthetic=summary["synthetic"],
        )
        for trial in summary["trials"]:
            if "measures" in trial:
                s.measures[int(trial["trial"])] = trial["measures"]
        for rec in summary["ssq"]:
            if rec["trial"]:
                s.totals[int(rec["trial"])] = float(rec["total"])
            elif rec["location"] == "standing" or rec["label"] == "post":
                s.post = float(rec["total"])
            else:
                s.baseline = float(rec["total"])
        for crash in summary["crashes"]:
            s.crashes.setdefault(int(crash["trial"]), []).append(crash_cause(crash))
        if s.totals or s.post is not None or s.baseline is not None:
            series.append(s)
    per_participant: dict[str, int] = {}
    for s in series:
        per_participant[s.label] = per_participant.get(s.label, 0) + 1
    for s in series:
        if per_participant[s.label] > 1:
            s.label = s.session
    return series


def mean_per_lap(series: list[Series]) -> dict[int, float]:
    laps = sorted({lap for s in series for lap in s.totals})
    out = {}
    for lap in laps:
        values = [s.totals[lap] for s in series if lap in s.totals]
        out[lap] = sum(values) / len(values)
    return out


def _fmt(v: float | None, signed: bool = False) -> str:
    if v is None:
        return "–"
    return f"{v:+.2f}" if signed else f"{v:.2f}"


@dataclass(frozen=True)
class Results:
    """The paper's quantities for a set of sessions."""

    sessions: int
    participants: int
    lap_min: stats.MeanSd  # over every lap driven
    exposure_min: stats.MeanSd  # over sessions
    trend: stats.Trend  # SSQ total per trial, over the sessions' slopes
    crashes: stats.MeanSd  # per session
    age: stats.MeanSd  # over participants who gave it
    sex: dict[str, int]
    experience_years: stats.MeanSd
    synthetic: int  # sessions with simulated answers


def results(series: list[Series]) -> Results:
    laps = [t / 60.0 for s in series for t in s.trial_s.values()]
    slopes = [s.slope for s in series if s.slope is not None]
    # One entry per participant for who they are (their last session's word counts).
    info = {s.participant: s.info for s in series}
    ages = [float(i["age"]) for i in info.values() if isinstance(i.get("age"), (int, float))]
    experience = [
        float(i["driving_experience_years"])
        for i in info.values()
        if isinstance(i.get("driving_experience_years"), (int, float))
    ]
    sex = collections.Counter(str(i["sex"]).lower() for i in info.values() if i.get("sex"))
    return Results(
        sessions=len(series),
        participants=len(info),
        lap_min=stats.mean_sd(laps),
        exposure_min=stats.mean_sd([s.exposure_s / 60.0 for s in series]),
        trend=stats.trend_over_participants(slopes),
        crashes=stats.mean_sd([float(s.crash_count) for s in series]),
        age=stats.mean_sd(ages),
        sex=dict(sorted(sex.items())),
        experience_years=stats.mean_sd(experience),
        synthetic=sum(1 for s in series if s.synthetic),
    )


def _sex_text(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in counts.items()) if counts else "–"


def _trend_text(t: stats.Trend) -> str:
    if t.slope is None:
        return "–"
    ci = "" if t.low is None or t.high is None else f" (95 % CI {t.low:+.2f} to {t.high:+.2f})"
    return f"{t.slope:+.2f}{ci}, n = {t.n}"


def comparison(series: list[Series]) -> list[str]:
    """The paper's figures beside this study's, as markdown lines."""
    r = results(series)
    paper_age = f"{PAPER_AGE[0]:.2f} ± {PAPER_AGE[1]:.2f}"
    rows = [
        ("participants", str(PAPER_PARTICIPANTS), f"{r.participants} ({r.sessions} session(s))"),
        ("lap time, min (mean ± SD)", f"{PAPER_LAP_MIN[0]:.2f} ± {PAPER_LAP_MIN[1]:.2f}", r.lap_min.text()),
        (
            "total exposure, min (mean ± SD)",
            f"{PAPER_EXPOSURE_MIN[0]:.2f} ± {PAPER_EXPOSURE_MIN[1]:.2f}",
            r.exposure_min.text(),
        ),
        ("SSQ total per trial (trend)", f"+{STUDY_SLOPE:.2f}", _trend_text(r.trend)),
        ("crashes per participant (mean ± SD over sessions)", "not reported", r.crashes.text()),
        ("age, years (mean ± SD)", paper_age, r.age.text()),
        ("sex", _sex_text(PAPER_SEX), _sex_text(r.sex)),
        ("driving experience, years (mean ± SD)", "not reported", r.experience_years.text()),
    ]
    simulated = (
        f" **{r.synthetic} of the {r.sessions} session(s) are simulated** (drivesim experiment simulate): "
        "their drivers are scripted and their SSQ answers and participant data synthetic."
        if r.synthetic
        else ""
    )
    lines = [
        "## The paper beside this study",
        "",
        "| quantity | paper (Pak & Maoz) | this study |",
        "|---|---|---|",
        *[f"| {a} | {b} | {c} |" for a, b, c in rows],
        "",
        "Lap time: every lap driven (a crashed lap with the time it was driven). Total exposure: the "
        "exposure clock at each session's end (familiarisation, laps and the seated SSQs; the paper's "
        "27.04 min presumably counts the same). Trend: the mean of the sessions' least-squares slopes "
        "of the SSQ total over the lap number, 95 % CI by Student's t over sessions (the paper gives "
        "the trend of the mean without an interval). SD is the sample SD (n − 1)." + simulated,
        "",
    ]
    return lines


MEASURE_HEADS = {
    "sdlp_m": "SDLP, m",
    "speed_mean": "mean speed, m/s",
    "speed_sd": "SD speed, m/s",
    "lane_exceedances": "lane exceedances",
    "steering_reversal_rate_per_min": "steering reversals / min",
}


def measures_table(series: list[Series]) -> list[str]:
    """Per session: each driving measure's mean ± SD over its laps; then over every lap."""
    if not any(s.measures for s in series):
        return []
    keys = list(MEASURE_HEADS)
    head = ["participant", "laps", *MEASURE_HEADS.values()]
    lines = [
        "## Driving performance per lap",
        "",
        "Mean ± SD over each session's laps (definitions and references: docs/experiment.md, "
        "'Driving measures'; per lap in each session's ssq.csv).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]

    def cell(values: list[float]) -> str:
        m = stats.mean_sd(values)
        if m.mean is None:
            return "–"
        return f"{m.mean:.2f}" + ("" if m.sd is None else f" ± {m.sd:.2f}")

    every: dict[str, list[float]] = {k: [] for k in keys}
    for s in series:
        if not s.measures:
            continue
        per = {k: [float(m[k]) for m in s.measures.values() if m.get(k) is not None] for k in keys}
        for k in keys:
            every[k] += per[k]
        lines.append("| " + " | ".join([s.label, str(len(s.measures)), *[cell(per[k]) for k in keys]]) + " |")
    n_laps = sum(len(s.measures) for s in series)
    lines.append("| " + " | ".join(["**all laps**", str(n_laps), *[cell(every[k]) for k in keys]]) + " |")
    lines.append("")
    return lines


def markdown(series: list[Series], figure: str) -> str:
    laps = sorted({lap for s in series for lap in s.totals})
    mean = mean_per_lap(series)
    mean_slope = least_squares_slope(sorted(mean.items()))
    head = ["participant", "baseline", *[f"lap {lap}" for lap in laps], "post", "slope / trial"]
    lines = [
        "# SSQ report",
        "",
        *comparison(series),
        "## SSQ total per lap",
        "",
        f"{len(series)} session(s). SSQ total score (Kennedy et al. 1993: 3.74 × the sum of the raw "
        "N, O and D sums) after each lap, before exposure (baseline) and standing after it (post). "
        "The slope is the least-squares trend of the total over the lap number.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for s in series:
        marks = [m for m in (s.status if s.status != "finished" else "", "simulated" if s.synthetic else "") if m]
        row = [s.label + (f" ({', '.join(marks)})" if marks else ""), _fmt(s.baseline)]
        row += [_fmt(s.totals.get(lap)) + (f" {CRASH_MARK}" if lap in s.crashes else "") for lap in laps]
        row += [_fmt(s.post), _fmt(s.slope, signed=True)]
        lines.append("| " + " | ".join(row) + " |")
    mean_row = ["**mean**", "", *[_fmt(mean.get(lap)) for lap in laps], "", f"**{_fmt(mean_slope, signed=True)}**"]
    lines.append("| " + " | ".join(mean_row) + " |")
    crash_laps = [
        f"{s.label} lap {lap} ({', '.join(c.replace('_', ' ') for c in causes)})"
        for s in series
        for lap, causes in sorted(s.crashes.items())
    ]
    lines += [
        "",
        f"{CRASH_MARK} = a crash in that lap (it ended the lap; its SSQ was taken at once). "
        + (f"Crash laps: {'; '.join(crash_laps)}." if crash_laps else "No crash laps."),
        "",
        f"Trend of the mean: {_fmt(mean_slope, signed=True)} per trial "
        f"(the study reports +{STUDY_SLOPE:.2f} per trial over six participants).",
        "",
        f"![SSQ total per lap]({figure})",
        "",
        *measures_table(series),
    ]
    return "\n".join(lines)


def plot(series: list[Series], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.5), dpi=120)
    any_crash = False
    for s in series:
        laps = sorted(s.totals)
        ax.plot(laps, [s.totals[lap] for lap in laps], marker="o", linewidth=1.2, alpha=0.8, label=s.label)
        crashed = [lap for lap in laps if lap in s.crashes]
        if crashed:
            ax.scatter(
                crashed,
                [s.totals[lap] for lap in crashed],
                marker="x",
                s=90,
                color="red",
                linewidths=2.0,
                zorder=5,
                label="crash lap" if not any_crash else None,
            )
            any_crash = True
    mean = mean_per_lap(series)
    if mean:
        laps = sorted(mean)
        ax.plot(laps, [mean[lap] for lap in laps], color="black", linewidth=3.0, marker="s", label="mean")
        slope = least_squares_slope(sorted(mean.items()))
        if slope is not None:
            mx = sum(laps) / len(laps)
            my = sum(mean.values()) / len(mean)
            ends = [laps[0], laps[-1]]
            trend = [my + slope * (x - mx) for x in ends]
            ax.plot(ends, trend, "k--", linewidth=1.0, label=f"trend {slope:+.2f}/trial")
        ax.set_xticks(laps)
    ax.set_xlabel("lap (trial)")
    ax.set_ylabel("SSQ total score")
    simulated = " (simulated)" if series and all(s.synthetic for s in series) else ""
    ax.set_title(f"SSQ total score per lap, each participant and the mean{simulated}")
    ax.set_ylim(bottom=-0.5)  # flat lines at zero stay visible above the axis
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", ncol=2)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def write_report(root: Path, out: Path | None = None) -> list[Path]:
    series = load_series(root)
    if not series:
        raise LookupError(f"no SSQ results under {root}")
    out = out or root
    out.mkdir(parents=True, exist_ok=True)
    figure = out / FIGURE
    plot(series, figure)
    summary = out / SUMMARY
    write_atomic(summary, markdown(series, FIGURE))
    return [figure, summary]


def report_data(root: Path) -> dict[str, Any]:
    """The report's numbers, for tests and other tools."""
    series = load_series(root)
    mean = mean_per_lap(series)
    return {
        "series": {
            s.label: {
                "totals": s.totals,
                "slope": s.slope,
                "post": s.post,
                "crash_laps": s.crashes,
                "trial_s": s.trial_s,
                "exposure_s": s.exposure_s,
                "measures": s.measures,
                "synthetic": s.synthetic,
            }
            for s in series
        },
        "mean": mean,
        "mean_slope": least_squares_slope(sorted(mean.items())),
        "results": results(series),
    }
