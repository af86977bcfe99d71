"""What the rig costs the machine: CPU per process, beside the transport floor of the same run.

    python -m tests.bench.bench_cpu [--seconds 60] [--rate 90] [--profile embedded] [--json FILE]

1. **The rig**: ``drivesim up`` of a profile (default: the embedded default) on a private rig
   (its own router port, pseudo-terminal, viewer ports, recording folder and port-claim folder),
   physics at ``--rate``, the seat armed until ACTIVE; then, over ``--seconds``, each process's
   CPU time (utime + stime from ``/proc/PID/stat``) as % of one core, and its CPU cost per event:
   µs per message it handled or step it took of its own (from its status counters: messages
   received on its inputs, its own loop's steps, messages the recorder wrote).
2. **The transport floor**, right after, the same way: a router and as many Python processes
   with Zenoh sessions as the rig has services (without the emulator, which stands in for
   hardware), all but one relaying a 500-byte message at ``--rate`` down a chain and the last
   subscribing to every link's key, doing no other work.

The ratio printed is the rig's total (router and services, without the emulator and the
launcher) over the floor's. Tables in markdown on stdout, progress on stderr, every figure in
``--json``. The machine is what it is: compare figures of one run, or runs under the same
conditions; run niced on a shared host (``nice -n 15``), and say so.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from drivesim.common.bus import Bus
from drivesim.common.config import RigConfig
from drivesim.services.launcher import wait_for_tcp
from tests.bench.common import machine, print_table, stop
from tests.conftest import child_env, free_port
from tests.support.arming import arm_until_active

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
NOT_COUNTED = ("emulator", "launcher")  # hardware stand-in and tooling: shown, not in the total
FLOOR_BYTES = 500
BREAKDOWN = Path(__file__).with_name("cpu_breakdown")  # its sitecustomize times the services' functions


def log(msg: str) -> None:
    print(f"[bench_cpu {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def cpu_s(pid: int) -> float:
    """utime + stime of every thread of a process so far, seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # fields 14 and 15 of proc(5)


def thread_cpu_s(pid: int) -> dict[str, float]:
    """utime + stime so far per thread name (``comm``: Zenoh's runtime names its threads; Python's
    show as the program's name, the main thread as ``main``), summed over the threads of that name, s."""
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                head, tail = f.read().rsplit(")", 1)
        except OSError:
            continue  # ended meanwhile
        name = "main" if tid == str(pid) else head.split("(", 1)[1].rstrip("0123456789-")  # rx-0, rx-1: "rx"
        fields = tail.split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    return out


def _thread_count(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return 0


def children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        found.append(int(entry))
            except (OSError, ValueError, IndexError):
                continue  # gone meanwhile
    return found


def process_name(pid: int) -> str:
    """``service/instance`` of a ``drivesim run`` child, ``router`` for the router."""
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        argv = f.read().decode(errors="replace").split("\0")
    if "router" in argv:
        return "router"
    if "run" in argv:
        service = argv[argv.index("run") + 1]
        instance = argv[argv.index("--instance") + 1] if "--instance" in argv else "main"
        return f"{service}/{instance}"
    return " ".join(argv)


@dataclass
class Proc:
    name: str
    pid: int
    cpu_start_s: float = 0.0
    cpu_end_s: float = 0.0
    events: int = -1  # messages handled + own steps in the window (-1: not known)
    detail: dict[str, int] = field(default_factory=dict)
    threads_start_s: dict[str, float] = field(default_factory=dict)
    threads_s: dict[str, float] = field(default_factory=dict)  # CPU in the window per thread name
    thread_count: int = 0  # threads at the window's end

    def open_window(self) -> None:
        """Read the process's CPU (whole and per thread) at the window's start."""
        self.cpu_start_s = cpu_s(self.pid)
        self.threads_start_s = thread_cpu_s(self.pid)

    def close_window(self) -> None:
        """Read it again at the window's end: the CPU in between, per thread too. The threads are
        read first here and last at the start, so the process's window holds theirs: a thread
        read after the process at the end counted CPU the process's figure had not (CI saw
        0.04 s more in the threads than in the whole)."""
        end_threads = thread_cpu_s(self.pid)
        self.cpu_end_s = cpu_s(self.pid)
        self.threads_s = {k: v - self.threads_start_s.get(k, 0.0) for k, v in end_threads.items()}
        self.thread_count = _thread_count(self.pid)

    def thread_percent(self, window_s: float) -> dict[str, float]:
        return {k: 100.0 * v / window_s for k, v in sorted(self.threads_s.items(), key=lambda kv: -kv[1])}

    def percent(self, window_s: float) -> float:
        return 100.0 * (self.cpu_end_s - self.cpu_start_s) / window_s

    def us_per_event(self) -> float:
        return 1e6 * (self.cpu_end_s - self.cpu_start_s) / self.events if self.events > 0 else float("nan")


@dataclass
class Run:
    what: str
    window_s: float
    procs: list[Proc]
    sink_received: int = -1  # the floor: messages the sink got in all (window and settling), as it counted

    def total(self) -> float:
        return sum(p.percent(self.window_s) for p in self.procs if p.name.split("/")[0] not in NOT_COUNTED)

    def as_dict(self) -> dict[str, Any]:
        return {
            "what": self.what,
            "window_s": self.window_s,
            "sink_received": self.sink_received,
            "total_percent_of_one_core": self.total(),
            "processes": [
                {
                    **asdict(p),
                    "percent_of_one_core": p.percent(self.window_s),
                    "us_per_event": p.us_per_event(),
                    "counted_in_total": p.name.split("/")[0] not in NOT_COUNTED,
                }
                for p in self.procs
            ],
        }


def event_counts(status: Any) -> dict[str, int]:
    """What a service handled so far: messages on its inputs, its own loop's steps, records written."""
    c = status.counters
    return {
        "received": sum(v for k, v in c.items() if k.startswith("in:") and k.endswith(":received")),
        "own_steps": int(c.get("loop:steps", 0)),
        "trigger_steps": int(c.get("trigger:steps", 0)),  # part of "received" (a trigger steps on arrival)
        "loop_wakeups": int(c.get("loop:wakeups", 0)),  # own steps and wake-ups that found nothing due
        "published": sum(v for k, v in c.items() if k.startswith("out:") and k.endswith(":sent")),
        "written": int(c.get("messages_written", 0)),
    }


def statuses(bus: Bus) -> dict[str, Any]:
    return {f"{s.service}/{s.instance}": s for _, s in bus.query("status", timeout_s=3.0).replies}


def rig_run(
    profile: str, rate: float, seconds: float, work: Path, py_spy: Path | None = None, breakdown: Path | None = None
) -> tuple[Run, dict[str, Any]]:
    rig = f"cpu{uuid.uuid4().hex[:8]}"
    router = f"tcp/127.0.0.1:{free_port()}"
    cfg = RigConfig().with_overrides(rig=rig, router=router)
    link = work / "smc3"
    run_dir = work / "run"
    run_dir.mkdir(mode=0o700)
    rig_file = work / "rig.toml"
    rig_file.write_text(
        f'[services.emulator]\nlink = "{link}"\n'
        f'[services.platform]\nserial_port = "{link}"\nframe_rate_hz = {min(rate, 100.0):g}\n'
        f"[services.physics]\nrate_hz = {rate:g}\n"
        f"[services.viewer]\nport = 0\ndriver_port = 0\n"
        f'[services.recorder]\noutput_dir = "{work / "runs"}"\n'
    )
    env = child_env(DRIVESIM_LOG="WARNING", XDG_RUNTIME_DIR=str(run_dir))
    if breakdown is not None:  # the services time their functions and write what they spent at exit
        breakdown.mkdir(parents=True, exist_ok=True)
        env["PYTHONPATH"] = os.pathsep.join([str(BREAKDOWN), env["PYTHONPATH"]])
        env["DRIVESIM_CPU_BREAKDOWN"] = str(breakdown)
    cmd = [
        sys.executable,
        "-m",
        "drivesim.services.cli",
        "up",
        "--config",
        str(rig_file),
        "--rig",
        rig,
        "--router",
        router,
        *(["--profile", profile] if profile else []),
    ]
    log(f"starting the rig ({profile or 'the rig file’s profile'}, physics at {rate:g} Hz)")
    with open(work / "up.log", "wb") as out:
        up = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        if not wait_for_tcp(router, 30):
            raise RuntimeError(f"the rig's router did not start; see {work / 'up.log'}")
        with Bus.open(cfg, "client") as bus:
            deadline = time.monotonic() + 60
            while not bus.query("status", service="platform", instance="main").replies:
                if time.monotonic() > deadline or up.poll() is not None:
                    raise RuntimeError(f"the platform did not start; see {work / 'up.log'}")
                time.sleep(0.2)
            log("arming the seat")
            arm_until_active(bus, 60.0, reset_latched=True)
            time.sleep(2.0)  # every service past its start-up
            procs = [Proc(process_name(pid), pid) for pid in children(up.pid)] + [Proc("launcher", up.pid)]
            before = statuses(bus)
            for p in procs:
                p.open_window()
            t0 = time.monotonic()
            spies = _start_py_spy(procs, seconds, py_spy) if py_spy else []
            _wait_with_progress("rig", seconds)
            for p in procs:
                p.close_window()
            window = time.monotonic() - t0
            after = statuses(bus)
            for spy in spies:
                spy.wait(60)
            plat_before, plat = before.get("platform/main"), after.get("platform/main")
            end = {
                "platform_mode_at_start": str(plat_before.detail.get("mode")) if plat_before else "absent",
                "platform_mode": str(plat.detail.get("mode")) if plat else "absent",
                "platform_reason": str(plat.detail.get("reason")) if plat else "",
                "physics_missed_frames": int(after["physics/main"].detail.get("missed_frames", -1))
                if "physics/main" in after
                else -1,
            }
        for p in procs:
            if p.name in before and p.name in after:
                b, a = event_counts(before[p.name]), event_counts(after[p.name])
                p.detail = {k: a[k] - b[k] for k in a}
                p.events = p.detail["received"] + p.detail["own_steps"] + p.detail["written"]
        return Run(f"rig ({profile or 'embedded'}, {rate:g} Hz)", window, sorted(procs, key=lambda p: p.name)), end
    finally:
        up.send_signal(signal.SIGTERM)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()


def _start_py_spy(procs: list[Proc], seconds: float, out: Path) -> list[subprocess.Popen[bytes]]:
    """Sample every service for the window (py-spy must be installed; it slows what it samples a
    little, so take the CPU figures from a run without it)."""
    out.mkdir(parents=True, exist_ok=True)
    spy = Path(sys.executable).with_name("py-spy")
    spies = []
    for p in procs:
        if p.name in ("router", "launcher"):
            continue
        name = p.name.replace("/", "-")
        spies.append(
            subprocess.Popen(
                [
                    str(spy),
                    "record",
                    "--nonblocking",  # (--native would need it to stop the process: refused with this)
                    "--threads",
                    "-r",
                    "200",
                    "-d",
                    f"{seconds:.0f}",
                    "-p",
                    str(p.pid),
                    "-f",
                    "raw",
                    "-o",
                    str(out / f"{name}.txt"),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
    return spies


def floor_run(n_procs: int, rate: float, seconds: float) -> Run:
    """A router and ``n_procs`` sessions: a source and relays down a chain, and a sink of all keys."""
    router = f"tcp/127.0.0.1:{free_port()}"
    prefix = f"drivesim/cpufloor{uuid.uuid4().hex[:6]}"
    links = max(1, n_procs - 1)
    log(f"transport floor: a router, {links} sessions relaying {FLOOR_BYTES} B at {rate:g} Hz, one sink of all")
    env = child_env(DRIVESIM_LOG="WARNING")
    py = [sys.executable, "-m"]
    started: list[tuple[str, subprocess.Popen[bytes]]] = []
    try:
        started.append(
            (
                "router",
                subprocess.Popen(
                    [*py, "drivesim.services.cli", "router", "--router", router, "--rig", "cpufloor"], env=env
                ),
            )
        )
        if not wait_for_tcp(router, 30):
            raise RuntimeError("the floor's router did not start")
        # Downstream first (all at once, then each waited for), so nothing the source sends is
        # lost to a link not yet declared.
        down = [("sink", [*py, "tests.bench.floor_node", router, "sink", f"{prefix}/**"])] + [
            (f"relay {i + 1}", [*py, "tests.bench.relay", router, "cpufloor", f"{prefix}/{i}", f"{prefix}/{i + 1}",
                                str(FLOOR_BYTES), "vehicle_state"])
            for i in range(links - 1, 0, -1)
        ]  # fmt: skip
        started += [(name, subprocess.Popen(argv, env=env, stdout=subprocess.PIPE)) for name, argv in down]
        for _, proc in started[1:]:
            _await_ready(proc)
        time.sleep(1.0)  # the declarations reach every session
        source = [*py, "tests.bench.floor_node", router, "source", f"{prefix}/1", f"{rate:g}", str(FLOOR_BYTES)]
        started.append(("source", subprocess.Popen(source, env=env, stdout=subprocess.PIPE)))
        _await_ready(started[-1][1])
        time.sleep(2.0)
        procs = [Proc(name, p.pid) for name, p in started]
        for p in procs:
            p.open_window()
        t0 = time.monotonic()
        _wait_with_progress("floor", seconds)
        for p in procs:
            p.close_window()
        window = time.monotonic() - t0
        # Each link handles about rate × window messages; the sink one per link per period.
        per_link = round(rate * window)
        for p in procs:
            if p.name != "router":  # peers link directly: the router forwards none of these
                p.events = links * per_link if p.name == "sink" else per_link
        run = Run(f"transport floor ({rate:g} Hz)", window, procs)
    finally:
        for _, child in reversed(started):
            stop(child)
    sink = dict(started)["sink"]
    assert sink.stdout is not None
    said = sink.stdout.read().decode().split()
    run.sink_received = int(said[said.index("handled") + 1]) if "handled" in said else 0
    return run


def _await_ready(proc: subprocess.Popen[bytes]) -> None:
    assert proc.stdout is not None
    if proc.stdout.readline().strip() != b"ready":
        raise RuntimeError(f"{proc.args!r} did not start")


def _wait_with_progress(what: str, seconds: float) -> None:
    end = time.monotonic() + seconds
    step = max(1.0, min(10.0, seconds / 6))
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(step, left))
        log(f"{what}: {seconds - max(0.0, end - time.monotonic()):.0f} / {seconds:g} s")


def report(rig: Run, floor: Run, end: dict[str, Any]) -> dict[str, Any]:
    rows: list[list[object]] = []
    for p in rig.procs:
        counted = p.name.split("/")[0] not in NOT_COUNTED
        d = p.detail
        what = f"{d.get('received', 0)} in, {d.get('own_steps', 0)} own steps, {d.get('published', 0)} out" + (
            f", {d['written']} written" if d.get("written") else ""
        )
        rows.append(
            [
                p.name + ("" if counted else " (not in total)"),
                f"{p.percent(rig.window_s):.1f}",
                what if p.events >= 0 else "-",
                f"{p.us_per_event():.0f}",
            ]
        )
    rows.append(["**whole rig**", f"**{rig.total():.1f}**", "", ""])
    print_table(
        f"{rig.what}: CPU over {rig.window_s:.0f} s (% of one core)",
        ["process", "% of one core", "events in the window", "µs CPU per event"],
        rows,
    )
    floor_rows = [
        [p.name, f"{p.percent(floor.window_s):.1f}", p.events, f"{p.us_per_event():.0f}"] for p in floor.procs
    ]
    floor_rows.append(["**floor**", f"**{floor.total():.1f}**", "", ""])
    print_table(
        f"{floor.what}: CPU over {floor.window_s:.0f} s (% of one core)",
        ["process", "% of one core", "messages handled", "µs CPU per message"],
        floor_rows,
    )
    # Where in each process: its threads by name (Python's own under the program's name).
    thread_rows = [
        [f"{r.what.split(' ')[0]}: {p.name}", ", ".join(f"{k} {v:.1f}" for k, v in p.thread_percent(r.window_s).items()
                                                      if v >= 0.05)]
        for r in (rig, floor)
        for p in r.procs
        if p.threads_s and p.name != "launcher"
    ]  # fmt: skip
    print_table("CPU per thread (% of one core)", ["process", "threads"], thread_rows)
    ratio = rig.total() / floor.total() if floor.total() > 0 else float("nan")
    print(
        f"\nwhole rig {rig.total():.1f} % / floor {floor.total():.1f} % = **{ratio:.2f}×** "
        f"(seat {end['platform_mode_at_start']} at the start, {end['platform_mode']} at the end "
        f"({end['platform_reason']}), physics missed {end['physics_missed_frames']} frames)"
    )
    return {
        "machine": machine(),
        "cores": os.cpu_count(),
        "load_average": os.getloadavg(),
        "rig": rig.as_dict(),
        "floor": floor.as_dict(),
        "ratio": ratio,
        "end": end,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0],
        epilog="Example: nice -n 15 python -m tests.bench.bench_cpu --seconds 60 --json cpu.json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seconds", type=float, default=60.0, help="measuring window per run, s (default 60)")
    parser.add_argument("--rate", type=float, default=90.0, help="physics rate and floor message rate, Hz (default 90)")
    parser.add_argument("--profile", default="", help="deploy profile to start (default: the rig's, 'embedded')")
    parser.add_argument(
        "--floor-processes",
        type=int,
        default=0,
        help="Python processes in the floor (default: the rig's services without the emulator)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write every figure to FILE as JSON")
    parser.add_argument(
        "--py-spy",
        metavar="DIR",
        type=Path,
        help="sample each service with py-spy (Python stacks, per thread) over the window, raw stacks into DIR "
        "(distorts the CPU figures a little; profile and measure in separate runs)",
    )
    parser.add_argument(
        "--breakdown",
        metavar="DIR",
        type=Path,
        help="each service times its main functions (thread CPU per call, tests/bench/cpu_breakdown) and "
        "writes a table per process into DIR when it stops (distorts the CPU figures a little)",
    )
    opts = parser.parse_args(argv)
    if opts.seconds <= 0 or opts.rate <= 0:
        parser.error("--seconds and --rate must be positive")
    print(f"# CPU benchmark on {machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="drivesim-cpu-") as tmp:
        rig, end = rig_run(opts.profile, opts.rate, opts.seconds, Path(tmp), opts.py_spy, opts.breakdown)
    services = [p for p in rig.procs if p.name not in ("router", "launcher") and not p.name.startswith("emulator/")]
    floor = floor_run(opts.floor_processes or len(services), opts.rate, opts.seconds)
    result = report(rig, floor, end)
    if opts.json:
        Path(opts.json).write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
