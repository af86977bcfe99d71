"""A service's log never blocks the thread that logs: records go to stderr from a writer thread,
and when the writer falls behind (stderr a pipe nobody drains) they are dropped and counted."""

from __future__ import annotations

import logging
import subprocess
import sys
import textwrap


def test_logging_to_a_stuck_stderr_never_blocks_and_says_what_it_dropped() -> None:
    # A child whose stderr is a pipe this test does not read until the child has logged far more
    # than a pipe holds (64 KiB): with a plain StreamHandler the child would block in write().
    code = textwrap.dedent(
        """
        import logging, sys, threading
        from drivesim.common.logs import LOG_QUEUE, setup_logging
        setup_logging("test/main", "INFO", background=True)
        log = logging.getLogger("t")
        done = threading.Event()
        def burst():
            for i in range(20 * LOG_QUEUE):
                log.warning("record %d %s", i, "x" * 200)
            done.set()
        threading.Thread(target=burst, daemon=True).start()
        print("returned" if done.wait(60.0) else "blocked", flush=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    first = proc.stdout.readline().strip()  # stderr is still unread here
    _, err = proc.communicate(timeout=60)
    assert first == "returned", (first, err[-500:])
    assert "log records dropped: the log writer fell behind" in err
    assert "record 0 " in err


def test_without_background_records_are_written_in_the_caller(capsys) -> None:
    from drivesim.common.logs import setup_logging

    root = logging.getLogger()
    saved = root.handlers[:], root.level
    try:
        setup_logging("tool", "INFO")
        logging.getLogger("t").info("at once")
        assert "tool INFO at once" in capsys.readouterr().err
    finally:
        root.handlers[:], root.level = saved[0], saved[1]
