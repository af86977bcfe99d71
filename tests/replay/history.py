"""Which commits changed what the cores do? The closed-loop lockstep session (the one the process
replay's reference is made from) built at every commit of a range and compared with the one before.

    .venv/bin/python -m tests.replay.history 6ec2709..main     # each first-parent commit after 6ec2709
    .venv/bin/python -m tests.replay.history HEAD~5..          # the last five, up to the work tree's HEAD

A refactoring claims "no change of behaviour": this shows it commit by commit, floats bit for bit
(tests/replay/compare.py). Each commit is checked out in a temporary git worktree and run there
with this environment's packages, its own sources first on the path; a commit that touches none
of common/, services/, deploy/ or tests/replay/ cannot change the session and is not built (--all
builds it anyway). About 4 s per commit built.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tests.replay import reference
from tests.replay.compare import compare
from tests.replay.stack import key_of

ROOT = Path(__file__).resolve().parents[2]
# What a commit must touch to change the session: the packages and the session's own definition.
SESSION_SOURCES = ("common/", "services/", "deploy/", "tests/replay/")
PACKAGES = ("common", "services", "deploy")  # mapped under drivesim. (pyproject's package-dir)
PARAMS_PREFIX = key_of("params", service="s", instance="i").removesuffix("s/i")
BUILD = (
    "import sys; from pathlib import Path; "
    "from tests.replay.process_replay import make_reference; make_reference(Path(sys.argv[1]))"
)


@dataclass(frozen=True)
class Verdict:
    word: str  # "same", "parameters only", "differs"
    detail: str = ""


def verdict(before: reference.Recording, after: reference.Recording) -> Verdict:
    """How the session at one commit compares with the one before it."""
    keys = {r.key for r in before.records} | {r.key for r in after.records}
    # The services' parameters are published at start (a key per service): a difference there
    # alone is a new or changed parameter, not a change in what the cores do.
    outputs = sorted(k for k in keys if not k.startswith(PARAMS_PREFIX))
    report = compare(before.records, after.records, outputs)
    if not report.ok:
        return Verdict("differs", report.text().splitlines()[0] if report.text() else "")
    if before.params != after.params or before.arm_ns != after.arm_ns:
        changed = sorted(
            f"{svc}.{name}"
            for svc in before.params.keys() | after.params.keys()
            for name in before.params.get(svc, {}).keys() | after.params.get(svc, {}).keys()
            if before.params.get(svc, {}).get(name) != after.params.get(svc, {}).get(name)
        )
        return Verdict("parameters only", ", ".join(changed))
    return Verdict("same")


def touches_session(changed_files: Sequence[str]) -> bool:
    return any(f.startswith(SESSION_SOURCES) for f in changed_files)


def _git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


def commits(revisions: str) -> list[str]:
    """The range's base and then its first-parent commits, oldest first (``A..B``: A, then each
    commit after it up to B)."""
    base, _, tip = revisions.partition("..")
    tip = tip or "HEAD"
    listed = _git("rev-list", "--first-parent", "--reverse", f"{base}..{tip}").split()
    return [_git("rev-parse", base).strip(), *listed]


def _shim(tmp: Path, worktree: Path) -> Path:
    """A folder with ``drivesim/`` mapping the packages to the worktree's sources, as installed."""
    pkg = tmp / "shim" / "drivesim"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    for name in PACKAGES:
        (pkg / name).symlink_to(worktree / name)
    return pkg.parent


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tests.replay.history", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1],
    )  # fmt: skip
    ap.add_argument("revisions", help="A..B: compare each first-parent commit after A with the one before it")
    ap.add_argument("--all", action="store_true", help="build every commit, even one that touches no session source")
    args = ap.parse_args(argv)
    if ".." not in args.revisions:
        ap.error("give a range, A..B")
    try:
        shas = commits(args.revisions)
    except subprocess.CalledProcessError as exc:
        ap.error(f"not a range git knows: {args.revisions} ({exc.stderr.strip()})")

    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory(prefix="drivesim-history-") as tmp_name:
        tmp = Path(tmp_name)
        worktree = tmp / "tree"
        _git("worktree", "add", "--quiet", "--detach", str(worktree), shas[0])
        try:
            shim = _shim(tmp, worktree)
            previous: reference.Recording | None = None
            for i, sha in enumerate(shas):
                short = sha[:7]
                subject = _git("log", "-1", "--format=%s", sha).strip()
                if i > 0 and not args.all and not touches_session(_git("diff", "--name-only", f"{sha}^1", sha).split()):
                    rows.append((short, "not built (no session source changed)", subject))
                    continue
                _git("checkout", "--quiet", "--detach", sha, cwd=worktree)
                out = tmp / f"{short}.mcap"
                print(f"[{i + 1}/{len(shas)}] {short} {subject[:70]}", file=sys.stderr, flush=True)
                built = subprocess.run(
                    [sys.executable, "-c", BUILD, str(out)], cwd=worktree, capture_output=True, text=True,
                    env={**os.environ, "PYTHONPATH": f"{shim}:{worktree}"},
                )  # fmt: skip
                if built.returncode != 0:
                    last = (built.stderr.strip().splitlines() or ["?"])[-1]
                    rows.append((short, f"cannot build: {last[:120]}", subject))
                    previous = None
                    continue
                session = reference.read(out)
                if previous is None:
                    rows.append((short, "base" if i == 0 else "built (nothing to compare with)", subject))
                else:
                    v = verdict(previous, session)
                    rows.append((short, f"{v.word}: {v.detail}" if v.detail else v.word, subject))
                previous = session
                out.unlink()
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=ROOT, capture_output=True)
    print("| commit | the closed-loop session against the commit before | subject |")
    print("|---|---|---|")
    for short, word, subject in rows:
        print(f"| {short} | {word} | {subject[:100]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
