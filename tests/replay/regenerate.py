"""Regenerate the process-replay reference after an intended change of physics, cueing, input or
the platform envelope.

    .venv/bin/python -m tests.replay.regenerate            # rewrite tests/data/process_replay.mcap if it changed
    .venv/bin/python -m tests.replay.regenerate --check    # only say what would change (exit 1 if anything)

It runs the scripted session closed-loop in lockstep (tests/replay/stack.py), compares it with the
current reference field by field and prints the first difference per key, then writes the new file
(unless nothing but the platform's wall-clock write stamps changed; ``--force`` writes anyway).
Commit the new reference together with the change that caused it.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from tests.replay import reference
from tests.replay.compare import compare
from tests.replay.process_replay import make_reference


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.replay.regenerate", description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", type=Path, default=reference.REFERENCE, help="reference file to write")
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 if the reference would change")
    ap.add_argument("--force", action="store_true", help="write even if nothing changed")
    args = ap.parse_args(argv)
    output: Path = args.output

    with tempfile.TemporaryDirectory() as tmp:
        fresh_path = make_reference(Path(tmp) / "fresh.mcap")
        fresh = reference.read(fresh_path)
        if output.exists():
            old = reference.read(output)
            keys = sorted({r.key for r in old.records} | {r.key for r in fresh.records})
            report = compare(old.records, fresh.records, keys)
            changed = not report.ok or old.params != fresh.params or old.arm_ns != fresh.arm_ns
            print(report.text() if not report.ok else "no message differs from the current reference")
            if old.params != fresh.params:
                print("the session parameters differ")
        else:
            changed = True
            print(f"{output} does not exist yet")
        if args.check:
            return 1 if changed else 0
        if not changed and not args.force:
            print(f"left {output} as it is")
            return 0
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(fresh_path, output)
    n = len(fresh.records)
    print(f"wrote {output}: {n} messages, {output.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
