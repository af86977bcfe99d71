"""The operator console and the report command.

    drivesim experiment run --participant P01 [--protocol NAME|FILE] [--answers FILE] [--results DIR]
    drivesim experiment report DIR [--out DIR]

``run`` hosts the experiment service in this process (on the rig's bus, like any service: status,
control, liveliness) and talks to it through its control operations. It shows the phase, lap and
times, and the seat's actual mode (what the platform reports, beside what the protocol asked);
says at once, loudly, when the platform stopped the seat by itself (e.g. its watchdog parked it
mid-lap: the operator re-arms it, nothing here does); reads each SSQ item for the experimenter
to say aloud and takes the answer (a bad value is said so and asked again, never stored); takes
FMS ratings when due; and marks a crash or aborts on command. Every entry is acknowledged with
what was recorded and when (``f 3`` → "FMS 3 recorded at exposure 04:12, lap 2 at 01:05").

In a terminal (also over plain ssh and in tmux) a status line stays fixed at the bottom — phase,
lap, lap time, exposure, seat mode, recording file, last FMS — while the log scrolls above it
(prompt_toolkit's bottom toolbar); ``--plain``, a pipe or TERM=dumb print it every 10 s instead.
``--answers FILE`` takes the answers from a file instead (tests, demos): whitespace-separated
tokens, ``#`` comments, each token answering the next prompt as if typed.

Ctrl-C stops the console; the session stays resumable: run the same command again.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import queue
import re
import select
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from drivesim.common.messages import ControlRequest
from drivesim.services.experiment import ssq

EXIT_FINISHED, EXIT_ABORTED, EXIT_INTERRUPTED = 0, 1, 3
STATUS_EVERY_S = 10.0
HELP = (
    "commands: c = mark a crash, f N = FMS rating N (0-20), n = next (end familiarisation/break), "
    "s = status, a = abort, e = emergency stop and abort, ? = this help"
)


class Refused(Exception):
    pass


class AnswersExhausted(Exception):
    pass


class Link:
    """The console's way to the experiment service: its control operations over the bus."""

    def __init__(self, call: Callable[[str, dict[str, Any]], dict[str, Any]]) -> None:
        self._call = call

    def op(self, name: str, **args: Any) -> dict[str, Any]:
        return self._call(name, args)

    def state(self) -> dict[str, Any]:
        return self.op("state")


def bus_link(bus: Any, instance: str) -> Link:
    def call(op: str, args: dict[str, Any]) -> dict[str, Any]:
        res = bus.query(
            "control",
            ControlRequest(op=op, args=args, origin="experiment console"),
            timeout_s=5.0,
            service="experiment",
            instance=instance,
        )
        if not res.replies:
            raise Refused(f"the experiment service did not answer: {res.errors}")
        reply = res.replies[0][1]
        if not reply.ok:
            raise Refused(reply.error)
        return dict(reply.result)

    return Link(call)


class Terminal:
    """Operator input from the terminal, with a timeout so the console can show time passing."""

    fixed_status = False  # True: the status line stays on screen by itself (no periodic repeat)

    def __init__(self, stdin: TextIO = sys.stdin, out: TextIO = sys.stdout) -> None:
        self.stdin = stdin
        self.out = out
        self.status = ""

    def run(self, work: Callable[[], int]) -> int:
        """Run the console's loop ``work`` with this terminal; returns its exit code."""
        return work()

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def ask(self, prompt: str) -> str:
        self.out.write(prompt)
        self.out.flush()
        line = self.stdin.readline()
        if not line:
            raise EOFError
        return line.strip()

    def command(self, timeout_s: float) -> str | None:
        """A command line if one is typed within ``timeout_s``, else None."""
        ready, _, _ = select.select([self.stdin], [], [], timeout_s)
        if not ready:
            return None
        line = self.stdin.readline()
        if not line:
            raise EOFError
        return line.strip()


_EOF, _INTERRUPT = object(), object()


class StatusTerminal(Terminal):
    """A terminal with the status line fixed at its bottom (prompt_toolkit's bottom toolbar) and the
    log scrolling above it. The console's loop runs in a worker thread; this thread owns the
    terminal, reads each line and hands it over. Ctrl-C and Ctrl-D reach the loop as
    KeyboardInterrupt and EOFError at its next read."""

    fixed_status = True

    def __init__(self) -> None:
        super().__init__()
        from prompt_toolkit import PromptSession

        self.lines: queue.Queue[object] = queue.Queue()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._prompt = "> "
        self.session: Any = PromptSession(
            message=lambda: self._prompt, bottom_toolbar=lambda: " " + self.status, refresh_interval=0.5
        )

    def run(self, work: Callable[[], int]) -> int:
        async def main() -> int:
            self._loop = asyncio.get_running_loop()
            worker = asyncio.ensure_future(asyncio.to_thread(work))
            try:
                while not worker.done():
                    reading = asyncio.ensure_future(self.session.prompt_async())
                    await asyncio.wait({worker, reading}, return_when=asyncio.FIRST_COMPLETED)
                    if not reading.done():
                        reading.cancel()
                        break
                    try:
                        self.lines.put(reading.result())
                    except KeyboardInterrupt:
                        self.lines.put(_INTERRUPT)
                    except EOFError:
                        self.lines.put(_EOF)
                return await worker
            finally:
                self._loop = None

        return asyncio.run(main())

    def _redraw(self) -> None:
        app = self.session.app
        if app.is_running:
            app.invalidate()

    def say(self, text: str) -> None:
        """Print above the prompt and status line; returns once it is on the screen."""
        loop = self._loop
        if loop is None:
            print(text, file=self.out, flush=True)
            return

        async def write() -> None:
            from prompt_toolkit.application import run_in_terminal

            def out() -> None:
                print(text, file=self.out, flush=True)

            if self.session.app.is_running:
                await run_in_terminal(out)  # the prompt and toolbar step aside and are drawn again below
            else:
                out()

        asyncio.run_coroutine_threadsafe(write(), loop).result()

    def _line(self, timeout_s: float | None) -> str | None:
        try:
            item = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if item is _INTERRUPT:
            raise KeyboardInterrupt
        if item is _EOF:
            raise EOFError
        return str(item).strip()

    def ask(self, prompt: str) -> str:
        self._prompt = prompt
        self._redraw()
        try:
            line = self._line(None)
        finally:
            self._prompt = "> "
            self._redraw()
        assert line is not None
        return line

    def command(self, timeout_s: float) -> str | None:
        self._redraw()  # the status may have changed
        return self._line(timeout_s)


def open_terminal(plain: bool = False) -> Terminal:
    """The status-line terminal where there is a real one to draw on, else plain lines."""
    tty = sys.stdin.isatty() and sys.stdout.isatty() and os.environ.get("TERM", "dumb") != "dumb"
    if plain or not tty:
        return Terminal()
    try:
        return StatusTerminal()
    except ImportError:  # an install without prompt_toolkit: plain lines still work
        return Terminal()


class AnswerFile(Terminal):
    """Answers from a file, as if typed; commands never come (the protocol runs by itself)."""

    def __init__(self, path: Path, out: TextIO = sys.stdout) -> None:
        super().__init__(sys.stdin, out)
        tokens: list[str] = []
        for line in path.read_text().splitlines():
            tokens.extend(line.split("#", 1)[0].split())
        self.tokens = tokens
        self.used = 0

    def ask(self, prompt: str) -> str:
        if self.used >= len(self.tokens):
            raise AnswersExhausted(f"the answers file ran out after {self.used} answers")
        token = self.tokens[self.used]
        self.used += 1
        self.say(f"{prompt}{token}")
        return token

    def command(self, timeout_s: float) -> str | None:
        time.sleep(min(timeout_s, 0.1))  # a UI poll: the state is read again right after
        return None


def _clock(seconds: float) -> str:
    s = int(max(seconds, 0))
    return f"{s // 60:02d}:{s % 60:02d}"


def status_line(st: dict[str, Any]) -> str:
    parts = [f"[{st['phase']}]"]
    if st["trials"]:
        parts.append(f"lap {st['trial']}/{st['trials']}")
    dur = f"/{_clock(st['phase_duration_s'])}" if st["phase_duration_s"] else ""
    parts.append(f"time {_clock(st['phase_elapsed_s'])}{dur}")
    parts.append(f"exposure {_clock(st['exposure_s'])}")
    parts.append(f"car {st['car'] or '-'}, platform {st['platform'] or '-'} (seat {_seat(st)})")
    if st["crashes"]:
        parts.append(f"crashes {st['crashes']}")
    if st["warnings"]:
        parts.append(f"warnings {st['warnings']}")
    if st.get("platform_alert"):
        parts.append(f"!! {st['platform_alert']}")
    return "  ".join(parts)


def status_bar(st: dict[str, Any], recording: str = "") -> str:
    """The fixed bottom line: what the experimenter needs at a glance."""
    parts = [f"{st['phase']}"]
    if st["trials"]:
        parts.append(f"lap {st['trial']}/{st['trials']}")
    if st["kind"] == "drive":
        parts.append(f"lap time {_clock(st['phase_elapsed_s'])}")
    else:
        dur = f"/{_clock(st['phase_duration_s'])}" if st["phase_duration_s"] else ""
        parts.append(f"time {_clock(st['phase_elapsed_s'])}{dur}")
    parts.append(f"exposure {_clock(st['exposure_s'])}")
    parts.append(f"seat {_seat(st)}")
    parts.append(f"rec {Path(recording).name}" if recording else "rec -")
    parts.append(f"FMS {st['fms']}" if st.get("fms", -1) >= 0 else "FMS -")
    if st.get("platform_alert"):
        parts.append(f"!! {st['platform_alert']}")
    return " | ".join(parts)


def _when(st: dict[str, Any]) -> str:
    """When an entry was recorded, as the session counts time."""
    at = f"at exposure {_clock(st['exposure_s'])}"
    if st["kind"] == "drive" and st["trial"]:
        at += f", lap {st['trial']} at {_clock(st['phase_elapsed_s'])}"
    return at


def _seat(st: dict[str, Any]) -> str:
    """The platform's actual mode as it reports it, '?' when nothing is heard from it."""
    mode = str(st.get("platform_mode") or "")
    return mode.upper().replace("_", " ") if mode else "?"


def alert_banner(alert: str) -> str:
    """A seat alert, to stand out in the scrolling console (with the terminal bell)."""
    bar = "!" * min(max(len(alert) + 8, 40), 100)
    return f"\a{bar}\n!!! {alert} !!!\n{bar}"


def _banner(st: dict[str, Any]) -> str:
    kind, phase = st["kind"], st["phase"]
    if kind == "familiarise":
        return (
            f"== {phase}: the car is held idle for {_clock(st['phase_duration_s'])}; give the instructions "
            "(drive carefully in the left lane, avoid crashes). n = start driving now."
        )
    if kind == "drive":
        return f"== {phase} of {st['trials']}: driving in the left lane. c = crash, f N = FMS, a = abort, ? = help"
    if kind in ("questionnaire", "post_exposure"):
        where = "standing, facing you, outside the simulator" if kind == "post_exposure" else "seated"
        return f"== {phase}: SSQ {st['administration']}, read each symptom aloud ({where})."
    if kind == "break":
        until = _clock(st["phase_duration_s"]) if st["phase_duration_s"] else "until you type n"
        return f"== {phase}: break ({until})."
    return f"== {phase}"


class Console:
    def __init__(self, link: Link, io: Terminal) -> None:
        self.link = link
        self.io = io
        self._alert = ""
        self.recording = ""  # the recorder's current file, kept up to date by whoever knows it

    def _show(self, st: dict[str, Any]) -> None:
        self.io.status = status_bar(st, self.recording)

    def _seat_news(self, st: dict[str, Any]) -> None:
        """Say a seat alert the moment it appears (and when it is over); the status line repeats it."""
        alert = str(st.get("platform_alert") or "")
        if re.sub(r"\d+", "#", alert) == re.sub(r"\d+", "#", self._alert):
            self._alert = alert  # the same alert, its count of seconds going up: the status line shows it
            return
        if alert:
            self.io.say(alert_banner(alert))
        else:
            self.io.say(f"  seat moving again ({_seat(st)})")
        self._alert = alert

    def run(self) -> int:
        last_step: tuple[int, int] | None = None
        last_status = 0.0
        while True:
            st = self.link.state()
            if st["kind"] in ("finished", "aborted"):
                self._summary(st)
                return EXIT_FINISHED if st["kind"] == "finished" else EXIT_ABORTED
            self._show(st)
            self._seat_news(st)
            here = (st["step"], st["administration"])
            if here != last_step:
                last_step = here
                self.io.say(_banner(st))
                last_status = time.monotonic()
            if st["waiting_for"] == "ssq":
                self.questionnaire(st)
                continue
            if st["fms_due"]:
                self.fms()
                continue
            if not self.io.fixed_status and time.monotonic() - last_status >= STATUS_EVERY_S:
                self.io.say(status_line(st))
                last_status = time.monotonic()
            line = self.io.command(1.0)
            if line:
                self.command(line)

    def _try(self, op: str, **args: Any) -> dict[str, Any] | None:
        try:
            return self.link.op(op, **args)
        except Refused as exc:
            self.io.say(f"  ! {exc}")
            return None

    def questionnaire(self, st: dict[str, Any]) -> None:
        administration = st["administration"]
        while True:
            item = st["ssq_item"]
            if st["waiting_for"] != "ssq" or st["administration"] != administration or not item:
                return
            text = self.io.ask(f"  {item:2d}/16 {ssq.ITEMS[item - 1]} (0 none, 1 slight, 2 moderate, 3 severe): ")
            if text.lower() in ("abort", "estop"):
                self._abort(estop=text.lower() == "estop")
                return
            try:
                value = ssq.parse_rating(text)
            except ValueError as exc:
                self.io.say(f"  ! {exc}; asked again")
                continue
            res = self._try("answer", administration=administration, item=item, value=value)
            if res is not None:
                self.io.say(f"  recorded {item}/16 {ssq.ITEMS[item - 1]} = {value} ({ssq.RATINGS[value]})")
            if res is not None and "completed" in res:
                done = res["completed"]
                self.io.say(
                    f"  SSQ {done['administration']} ({done['label']}) complete: total {done['total']:.2f}, "
                    f"recorded {_when(res['state'])}"
                )
            st = self.link.state()
            self._show(st)
            self._seat_news(st)

    def fms(self) -> None:
        text = self.io.ask("  FMS: 'from 0, no sickness at all, to 20, frank sickness, how do you feel?' 0-20: ")
        try:
            value = int(text)
        except ValueError:
            self.io.say(f"  ! {text!r} is not a whole number 0-20; asked again")
            return
        self._fms(value)

    def _fms(self, value: int) -> None:
        res = self._try("fms", value=value)
        if res is not None:
            self._show(res["state"])
            self.io.say(f"  FMS {value} recorded {_when(res['state'])}")

    def command(self, line: str) -> None:
        word, _, rest = line.partition(" ")
        word = word.lower()
        if word in ("c", "crash"):
            st = self.link.state()  # the lap it ends
            res = self._try("crash")
            if res is not None:
                at = _when({**st, "exposure_s": res["state"]["exposure_s"]})
                self.io.say(f"  crash marked {at}: the lap ends; the SSQ follows now")
        elif word in ("f", "fms"):
            try:
                value = int(rest)
            except ValueError:
                self.io.say("  ! write f and a whole number 0-20, e.g. f 3")
            else:
                self._fms(value)
        elif word.isdigit():
            self._fms(int(word))
        elif word in ("n", "next"):
            st = self.link.state()  # the step it ends
            res = self._try("continue")
            if res is not None:
                at = _when({**st, "exposure_s": res["state"]["exposure_s"]})
                self.io.say(f"  {st['phase']} ended by the operator {at}")
        elif word in ("s", "status"):
            self.io.say(status_line(self.link.state()))
        elif word in ("a", "abort"):
            self._abort(estop=False)
        elif word in ("e", "estop"):
            self._abort(estop=True)
        else:
            self.io.say(HELP)

    def _abort(self, estop: bool) -> None:
        sure = self.io.ask("  abort the session" + (" with an emergency stop" if estop else "") + "? type yes: ")
        if sure.lower() != "yes":
            self.io.say("  not aborted")
            return
        reason = "emergency stop by the operator" if estop else "aborted by the operator"
        res = self._try("abort", reason=reason, estop=estop)
        if res is not None:
            self.io.say(f"  {reason}: recorded {_when(res['state'])}")

    def _summary(self, st: dict[str, Any]) -> None:
        self.io.say(f"== session {st['session']} {st['kind']}: exposure {_clock(st['exposure_s'])}")
        if st["lap_times"]:
            self.io.say("  lap times: " + ", ".join(f"{t:.1f} s" for t in st["lap_times"]))


# ------------------------------------------------------------------ commands


def register(sub: Any, rig_options: Callable[[argparse.ArgumentParser], None]) -> Any:
    """Add ``experiment run`` and ``experiment report``; returns the actions, to which
    drivesim.services.simulate adds ``simulate``."""
    p = sub.add_parser("experiment", help="run a participant's session (operator console) or report results")
    exp = p.add_subparsers(dest="experiment_command", metavar="ACTION", required=True)

    r = exp.add_parser("run", help="run a session of a protocol with the operator console")
    r.add_argument("--participant", required=True, help="participant code, e.g. P01 (letters, digits, - and _)")
    r.add_argument("--protocol", default="study", help="shipped protocol name (study, demo) or a TOML file")
    r.add_argument("--answers", metavar="FILE", help="take the answers from FILE instead of the terminal")
    r.add_argument("--results", metavar="DIR", default="results", help="results folder (default ./results)")
    r.add_argument("--new-session", action="store_true", help="do not resume the participant's unfinished session")
    r.add_argument("--instance", default="main", help="experiment instance name (default main)")
    r.add_argument("--recorder", default="main", help="recorder instance whose file the status line shows")
    r.add_argument("--plain", action="store_true", help="plain lines: no fixed status line (the status every 10 s)")
    rig_options(r)
    r.set_defaults(func=cmd_run)

    rep = exp.add_parser("report", help="SSQ totals per lap, trend per trial, figure and summary")
    rep.add_argument("dir", help="results folder (as written by 'experiment run')")
    rep.add_argument("--out", metavar="DIR", help="where to write report.md and the figure (default: DIR)")
    rep.set_defaults(func=cmd_report)
    return exp


def cmd_run(args: argparse.Namespace) -> int:
    from drivesim.common.bus import Bus
    from drivesim.common.clock import SystemClock
    from drivesim.common.logs import setup_logging
    from drivesim.common.runtime import ServiceShell, build_core
    from drivesim.services.experiment.service import ExperimentService
    from drivesim.services.toolkit import load_config

    cfg = load_config(args)
    extra = {
        "participant": args.participant,
        "protocol": args.protocol,
        "results_dir": args.results,
        "new_session": args.new_session,
    }
    core = build_core(ExperimentService, cfg, args.instance, extra)
    io: Terminal = AnswerFile(Path(args.answers)) if args.answers else open_terminal(args.plain)
    setup_logging(f"experiment/{args.instance}", args.log or "WARNING")  # the console owns the terminal
    with Bus.open(cfg, cfg.zenoh.mode) as bus:
        shell = ServiceShell(core, bus, SystemClock())
        ready = threading.Event()
        thread = threading.Thread(target=shell.run, kwargs={"ready": ready.set}, name="experiment", daemon=True)
        thread.start()
        if not ready.wait(15.0):
            print("drivesim: the experiment service did not start", file=sys.stderr)
            return 2
        assert isinstance(core, ExperimentService) and core.store is not None
        store = core.store
        io.say(f"session {store.session} of {args.participant}, protocol {args.protocol}; results in {store.folder}")
        code = EXIT_INTERRUPTED
        console = Console(bus_link(bus, args.instance), io)
        done = threading.Event()
        watcher = threading.Thread(target=watch_recording, args=(bus, args.recorder, console, done), daemon=True)
        watcher.start()
        try:
            code = io.run(console.run)
        except KeyboardInterrupt:
            io.say("\nstopped; the session stays resumable: run the same command again")
        except (EOFError, AnswersExhausted) as exc:
            io.say(f"\nno more input ({exc or 'end of input'}); the session stays resumable")
        finally:
            done.set()
            shell.request_stop()
            thread.join(10.0)
            # Before the session closes: a thread still inside a Zenoh query when the interpreter
            # shuts down is torn down through Rust frames, and the process aborts ("FATAL: exception
            # not rethrown", exit 134; seen once in CI). Its query times out within a second.
            watcher.join(5.0)
        return code


def watch_recording(bus: Any, instance: str, console: Console, done: threading.Event, every_s: float = 2.0) -> None:
    """Keep the console's recording file up to date from the recorder's status (its own thread:
    a recorder that does not answer never holds the console)."""
    while not done.is_set():
        try:
            res = bus.query("status", timeout_s=1.0, service="recorder", instance=instance)
            detail = res.replies[0][1].detail if res.replies else {}
            console.recording = str(detail.get("path", "")) if detail.get("recording") else ""
        except Exception:  # the bus is closing: the console is finishing too
            return
        done.wait(every_s)


def cmd_report(args: argparse.Namespace) -> int:
    from drivesim.services.experiment.report import write_report

    written = write_report(Path(args.dir), Path(args.out) if args.out else None)
    for path in written:
        print(f"wrote {path}")
    return 0
