"""The study's analysis: SSQ total per lap per participant, the mean, the trend per trial, and a
figure like the paper's Figure 6 ("Total score of SSQ for each participant and on average").

The trend is the least-squares slope of the total score over the lap number (the paper reports
+1.44 per trial for the mean of its six participants). Read from the session logs (the truth);
when a lap was driven twice (``on_crash = "repeat"``) its last SSQ counts. A lap in which a crash
happened (physics: ``barrier``, ``off_road``; or marked by the operator) is marked, in the table
(✗ and a list of the crash laps with their causes) and in the figure (a red cross).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivesim.services.experiment.results import LOG, crash_cause, find_sessions, read_log, summarise, write_atomic

STUDY_SLOPE = 1.44  # SSQ total per trial, Pak & Maoz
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

    @property
    def slope(self) -> float | None:
        return least_squares_slope(sorted(self.totals.items()))


def least_squares_slope(points: list[tuple[int, float]] | list[tuple[float, float]]) -> float | None:
    if len(points) < 2:
        return None
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    if sxx == 0:
        return None
    return sum((x - mx) * (y - my) for x, y in points) / sxx


def load_series(root: Path) -> list[Series]:
    series: list[Series] = []
    for folder in find_sessions(root):
        summary = summarise(read_log(folder / LOG))
        s = Series(summary["participant"] or folder.parent.name, summary["session"], status=summary["status"])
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


def markdown(series: list[Series], figure: str) -> str:
    laps = sorted({lap for s in series for lap in s.totals})
    mean = mean_per_lap(series)
    mean_slope = least_squares_slope(sorted(mean.items()))
    head = ["participant", "baseline", *[f"lap {lap}" for lap in laps], "post", "slope / trial"]
    lines = [
        "# SSQ report",
        "",
        f"{len(series)} session(s). SSQ total score (Kennedy et al. 1993: 3.74 × the sum of the raw "
        "N, O and D sums) after each lap, before exposure (baseline) and standing after it (post). "
        "The slope is the least-squares trend of the total over the lap number.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for s in series:
        row = [s.label + ("" if s.status == "finished" else f" ({s.status})"), _fmt(s.baseline)]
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
    ax.set_title("SSQ total score per lap, each participant and the mean")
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
            s.label: {"totals": s.totals, "slope": s.slope, "post": s.post, "crash_laps": s.crashes} for s in series
        },
        "mean": mean,
        "mean_slope": least_squares_slope(sorted(mean.items())),
    }
