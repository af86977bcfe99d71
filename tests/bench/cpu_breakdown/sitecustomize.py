"""bench_cpu --breakdown: thread CPU per function inside the rig's services, where a sampling
profiler cannot keep up (py-spy fell seconds behind on the loaded 2-core host and took waits for work).

Imported at start-up by every Python process that has this folder on ``PYTHONPATH`` and
``DRIVESIM_CPU_BREAKDOWN`` set (a folder): in a ``drivesim ... run SERVICE`` process it wraps the
functions below with thread-CPU accumulators (``time.thread_time_ns``, about 1 µs a call) and,
at exit, writes ``SERVICE-PID.txt`` there: % of one core, calls a second and µs per call, over
the process's life (start-up and arming included). Nested functions count in each; a function
missing from the installed code is skipped.
"""

from __future__ import annotations

import os
import sys

WRAPPED = {
    "*": [
        ("drivesim.common.runtime", "ServiceShell._step_once"),
        ("drivesim.common.runtime", "ServiceShell._run_controls"),
        ("drivesim.common.runtime", "ServiceShell._publish"),
        ("drivesim.common.runtime", "ServiceShell._fill_inbox"),
        ("drivesim.common.runtime", "ServiceShell.status"),
        ("drivesim.common.bus", "Waker.wait"),
        ("drivesim.common.bus", "Subscriber._pull"),
        ("drivesim.common.bus", "Subscriber._receive"),
        ("drivesim.common.bus", "BackgroundPublisher.put"),
        ("drivesim.common.bus", "Publisher.put"),
    ],
    "platform": [
        ("drivesim.services.platform.service", "PlatformService.step"),
        ("drivesim.services.platform.service", "PlatformService._tick"),
        ("drivesim.services.platform.service", "PlatformService._state_msg"),
        ("drivesim.services.platform.core", "SafetyController.step"),
        ("drivesim.services.platform.core", "SafetyController.snapshot"),
        ("drivesim.services.platform.core", "SafetyController.feed_serial"),
        ("drivesim.services.platform.envelope", "Envelope.limit"),
        ("drivesim.services.platform.envelope", "Envelope.accept"),
        ("drivesim.services.platform.serial_link", "SerialLink.write"),
        ("drivesim.services.platform.serial_link", "SerialLink.read"),
        ("drivesim.services.platform.selector", "SourceSelector.next_command"),
        ("drivesim.services.platform.selector", "SourceSelector.receive"),
    ],
    "recorder": [
        ("drivesim.services.recorder.core", "RecorderCore.step"),
        ("drivesim.services.recorder.core", "RecorderCore._record"),
        ("drivesim.services.recorder.core", "RecorderCore._maintain"),
        ("drivesim.services.recorder.service", "_sample"),
        ("drivesim.services.recorder.mcapfile", "RecordingFile.add"),
        ("drivesim.services.recorder.mcapfile", "RecordingFile.flush"),
        ("drivesim.services.recorder.mcapfile", "RecordingFile.fsync"),
    ],
}


def _install(service: str, out_dir: str) -> None:
    import atexit
    import collections
    import importlib
    import time

    cpu_ns: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()
    now = time.thread_time_ns

    def wrap(module: str, qualname: str) -> None:
        try:
            owner = importlib.import_module(module)
            *path, name = qualname.split(".")
            for part in path:
                owner = getattr(owner, part)
            inner = getattr(owner, name)
        except (ImportError, AttributeError):
            return

        def timed(*args: object, **kwargs: object) -> object:
            t = now()
            try:
                return inner(*args, **kwargs)
            finally:
                cpu_ns[qualname] += now() - t
                calls[qualname] += 1

        setattr(owner, name, timed)

    for module, qualname in WRAPPED["*"] + WRAPPED.get(service, []):
        wrap(module, qualname)
    started = time.monotonic_ns()

    def dump() -> None:
        wall_s = (time.monotonic_ns() - started) / 1e9
        with open(os.path.join(out_dir, f"{service}-{os.getpid()}.txt"), "w") as f:
            print(f"# {service}: thread CPU per function over {wall_s:.1f} s of the process's life", file=f)
            print("| function | % of one core | calls/s | µs per call |", file=f)
            print("|---|---|---|---|", file=f)
            for name, ns in cpu_ns.most_common():
                print(f"| {name} | {100 * ns / 1e9 / wall_s:.2f} | {calls[name] / wall_s:.1f} | "
                      f"{ns / calls[name] / 1e3:.1f} |", file=f)  # fmt: skip

    atexit.register(dump)


_out = os.environ.get("DRIVESIM_CPU_BREAKDOWN")
if _out and "run" in sys.argv[:-1]:
    _install(sys.argv[sys.argv.index("run") + 1], _out)
