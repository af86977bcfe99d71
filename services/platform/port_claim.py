"""Who opened the SMC3 port last, so a restarted platform knows whether it may open it again.

Opening the port resets a stock SMC3 (DTR): after its bootloader the firmware drives every motor
to mid-travel at full power, with whoever sits on the seat. The first open at a service's start is
the operator's doing (they started it, and were told). A platform process that was restarted by
the launcher or systemd after a crash is not: the seat may be occupied and tilted. A claim file
records the pid that holds the port open; a clean stop removes it. A new process that finds the
claim of a process that is gone knows its predecessor died with the port open, and leaves the
port closed until the operator says ``drivesim platform reconnect``.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from pathlib import Path


def default_claim_dir() -> Path:
    """A folder emptied at boot where that exists ($XDG_RUNTIME_DIR, /run/drivesim as root), else /tmp."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime):
        return Path(runtime)
    run = Path("/run/drivesim")
    with contextlib.suppress(OSError):
        run.mkdir(mode=0o755, exist_ok=True)
        if os.access(run, os.W_OK):
            return run
    return Path(tempfile.gettempdir())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process, alive
    return True


class PortClaim:
    """The claim file for one serial port path."""

    def __init__(self, port: str, folder: str | os.PathLike[str] | None = None) -> None:
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", os.path.abspath(port)).strip("_")
        self.path = Path(folder) if folder else default_claim_dir()
        self.path = self.path / f"drivesim-platform-{name}.claim"

    def orphaned_by(self) -> int | None:
        """The pid of a process that held the port open and is gone without releasing it."""
        try:
            text = self.path.read_text().strip()
        except (FileNotFoundError, OSError):
            return None
        try:
            pid = int(text)
        except ValueError:
            return -1  # unreadable: treat as orphaned (the safe side)
        if pid == os.getpid() or _alive(pid):
            return None
        return pid

    def claim(self) -> None:
        """This process now holds the port open."""
        tmp = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
        with contextlib.suppress(OSError):
            tmp.write_text(f"{os.getpid()}\n")
            os.replace(tmp, self.path)

    def release(self) -> None:
        """A clean close: the next process may open the port at its start."""
        with contextlib.suppress(OSError):
            if self.path.read_text().strip() == str(os.getpid()):
                self.path.unlink()
