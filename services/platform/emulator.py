"""SMC3 controller emulator on a real pseudo-terminal, for tests and for running without a rig.

It speaks the v0.7.0 protocol byte for byte (see ``reference/smc3-protocol.md``):

* the firmware receive state machine (idle discards, 4 bytes after ``[``, trailing ``]`` check);
* targets clamped to the clip band, **the last target held forever** (there is no park), power-up
  targets 512 (the stock firmware drives every motor to mid-travel when it starts);
* the 15 s comms timeout that only quarters the drive (modelled as quartered motor speed);
* cutoff band trips that latch a motor disabled until ``[ena]``/``[enN]``, with the v0.7.0 bug
  that motors 2 and 3 use motor 1's lower cutoff;
* read-back ``[rdX]`` (8-bit position replies), ``[moN]`` streaming every 20 ms, ``[ver]``,
  parameter writes and reads, ``[sav]``.

Motors are rate-limited trackers (default 1200 counts/s = 80°/s at 15 counts/°).

Fault injection at run time: stuck motor, miswired (mirrored) motor, garbage bytes towards the
host, and unplug/replug. Unplug closes the pty master, so the host's side sees EOF/EIO; replug
makes a new pty and re-points the stable symlink (``link_path``) the host reopens.

Every executed frame is logged with its time so tests can check what reached the "hardware".
Run standalone: ``python -m drivesim.services.platform.emulator --link /tmp/smc3``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from drivesim.services.platform.smc3 import (
    EXPECTED_VERSION,
    FirmwareFrameParser,
    MotorTuning,
    encode_frame,
    encode_position_reply,
    encode_status_reply,
    tuning_letters,
)

COMMS_TIMEOUT_S = 15.0  # 60000 ticks of 250 µs
MONITOR_PERIOD_S = 0.020  # 80 × 250 µs
PID_RATE_HZ = 4000.0


@dataclass(frozen=True, slots=True)
class ReceivedFrame:
    """One frame the emulated firmware executed."""

    time_s: float
    cmd: str
    d1: int
    d2: int

    @property
    def value16(self) -> int:
        return self.d1 * 256 + self.d2

    @property
    def is_target(self) -> bool:
        return self.cmd in ("A", "B", "C")


class _Motor:
    __slots__ = ("disabled", "miswired", "position", "stuck", "target", "tuning")

    def __init__(self, position: float, target: int, tuning: MotorTuning) -> None:
        self.position = float(position)
        self.target = target
        self.tuning = tuning
        self.disabled = False
        self.stuck = False
        self.miswired = False


class Smc3Emulator:
    """An SMC3 box behind a pty; ``link_path`` is a symlink to the current slave device."""

    def __init__(
        self,
        link_path: str | os.PathLike[str],
        *,
        initial_counts: Sequence[float] = (512, 512, 512),
        initial_targets: Sequence[int] = (512, 512, 512),
        speed_counts_s: float = 1200.0,
        tick_s: float = 0.001,
        version: int = EXPECTED_VERSION,
        tuning: MotorTuning | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link_path = Path(link_path)
        self.speed_counts_s = float(speed_counts_s)
        self.tick_s = tick_s
        self.version = version
        self._clock = clock
        base = tuning or MotorTuning()
        self._motors = [_Motor(initial_counts[i], int(initial_targets[i]), base) for i in range(3)]
        for m in self._motors:
            m.target = self._clip(m, m.target)
        self._divider = 1
        self._pwm_freq = (0, 0)
        self._lock = threading.RLock()
        self._parser = FirmwareFrameParser()
        self._received: list[ReceivedFrame] = []
        self._outbox = bytearray()
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self.slave_name: str | None = None
        self._monitor = 0
        self._next_monitor = 0.0
        self._last_frame_time = clock()
        self._last_tick = clock()
        self._pid_loops_at_read = clock()
        self.saved = 0
        self.dropped_reply_bytes = 0
        self.plug_count = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> Smc3Emulator:
        self._plug()
        self._last_tick = self._last_frame_time = self._clock()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="smc3-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._unplug_locked()

    def __enter__(self) -> Smc3Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _plug(self) -> None:
        with self._lock:
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no line discipline: bytes pass through untouched
            os.set_blocking(master, False)
            self._master_fd, self._slave_fd = master, slave
            self.slave_name = os.ttyname(slave)
            tmp = self.link_path.with_name(self.link_path.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.link_path)  # atomic: the host never sees a half-made link
            self.plug_count += 1

    def _unplug_locked(self) -> None:
        for fd in (self._master_fd, self._slave_fd):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master_fd = self._slave_fd = None
        with contextlib.suppress(FileNotFoundError):
            self.link_path.unlink()

    # -- fault injection ------------------------------------------------------------------------

    def unplug(self) -> None:
        """Pull the USB cable: the pty master closes, the host side sees EOF/EIO, the link vanishes."""
        with self._lock:
            self._unplug_locked()
            self._monitor = 0

    def replug(self) -> None:
        """Plug back in: a new pty behind the same ``link_path``."""
        with self._lock:
            if self._master_fd is None:
                self._plug()

    @property
    def plugged(self) -> bool:
        return self._master_fd is not None

    def set_stuck(self, motor: int, stuck: bool = True) -> None:
        with self._lock:
            self._motors[motor - 1].stuck = stuck

    def set_miswired(self, motor: int, miswired: bool = True) -> None:
        """The motor drives the mirror image of its target (direction wired backwards)."""
        with self._lock:
            self._motors[motor - 1].miswired = miswired

    def inject_garbage(self, data: bytes) -> None:
        """Queue raw bytes towards the host, between reply frames."""
        with self._lock:
            self._outbox += data

    def set_position(self, motor: int, counts: float) -> None:
        with self._lock:
            self._motors[motor - 1].position = float(counts)

    # -- inspection -----------------------------------------------------------------------------

    @property
    def received(self) -> list[ReceivedFrame]:
        with self._lock:
            return list(self._received)

    def target_frames(self) -> list[ReceivedFrame]:
        with self._lock:
            return [f for f in self._received if f.is_target]

    @property
    def positions(self) -> tuple[float, float, float]:
        with self._lock:
            return (self._motors[0].position, self._motors[1].position, self._motors[2].position)

    @property
    def targets(self) -> tuple[int, int, int]:
        with self._lock:
            return (self._motors[0].target, self._motors[1].target, self._motors[2].target)

    @property
    def disabled(self) -> tuple[bool, bool, bool]:
        with self._lock:
            return (self._motors[0].disabled, self._motors[1].disabled, self._motors[2].disabled)

    @property
    def parse_errors(self) -> int:
        with self._lock:
            return self._parser.errors

    def wait_for(self, predicate: Callable[[Smc3Emulator], bool], timeout_s: float) -> bool:
        """Poll ``predicate(self)`` until true or the deadline passes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.002)
        return predicate(self)

    # -- the firmware ---------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            fd = self._master_fd
            if fd is None:
                time.sleep(self.tick_s)
                with self._lock:
                    self._advance(self._clock())
                continue
            try:
                readable, _, _ = select.select([fd], [], [], self.tick_s)
            except (OSError, ValueError):  # fd closed by unplug() between the check and select
                continue
            with self._lock:
                if self._master_fd != fd:
                    continue
                if readable:
                    try:
                        data = os.read(fd, 4096)
                    except OSError as exc:
                        if exc.errno not in (errno.EAGAIN, errno.EIO):
                            raise
                        data = b""
                    now = self._clock()
                    for frame in self._parser.feed(data):
                        self._execute(now, *frame)
                self._advance(self._clock())
                self._flush()

    def _flush(self) -> None:
        if not self._outbox or self._master_fd is None:
            return
        try:
            written = os.write(self._master_fd, bytes(self._outbox))
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EIO):
                raise
            written = 0
            if exc.errno == errno.EAGAIN:  # host not reading: a real UART would overrun too
                self.dropped_reply_bytes += len(self._outbox)
                written = len(self._outbox)
        del self._outbox[:written]

    @staticmethod
    def _clip(motor: _Motor, target: int) -> int:
        low, high = motor.tuning.clip_band
        return min(high, max(low, target))

    def _advance(self, now: float) -> None:
        dt = max(0.0, now - self._last_tick)
        self._last_tick = now
        speed = self.speed_counts_s
        if now - self._last_frame_time > COMMS_TIMEOUT_S:
            speed *= 0.25  # PowerScale 7 -> 9: PID output quartered, target still held
        cutoff_low = self._motors[0].tuning.cutoff_min  # v0.7.0 bug: motor 1's value for all
        for m in self._motors:
            if m.disabled or m.stuck:
                continue
            goal = 1023 - m.target if m.miswired else m.target
            step = speed * dt
            error = goal - m.position
            m.position += max(-step, min(step, error))
            if not cutoff_low <= m.position <= 1023 - m.tuning.cutoff_min:
                m.disabled = True  # latched until [ena] / [enN] or reset
        if self._monitor and now >= self._next_monitor:
            self._next_monitor = now + MONITOR_PERIOD_S
            self._outbox += self._position_reply(self._monitor) + self._status_reply(self._monitor)

    def _position_reply(self, motor: int) -> bytes:
        m = self._motors[motor - 1]
        return encode_position_reply(motor, round(m.position), m.target)

    def _status_reply(self, motor: int) -> bytes:
        bits = sum(1 << i for i, m in enumerate(self._motors) if m.disabled)
        m = self._motors[motor - 1]
        error = abs(m.target - m.position)
        pwm = 0 if m.disabled or error < 1 else min(m.tuning.pwm_max, m.tuning.pwm_min + int(error))
        return encode_status_reply(motor, self._divider, bits, pwm)

    def _execute(self, now: float, cmd: int, d1: int, d2: int) -> None:
        self._received.append(ReceivedFrame(now, chr(cmd), d1, d2))
        self._last_frame_time = now  # every executed frame resets the comms timeout
        c = chr(cmd)
        if c in "ABC":
            m = self._motors["ABC".index(c)]
            m.target = self._clip(m, d1 * 256 + d2)
        elif c == "r" and d1 == ord("d"):
            self._outbox += self._read_reply(chr(d2))
        elif c == "m" and d1 == ord("o") and ord("0") <= d2 <= ord("3"):
            self._monitor = d2 - ord("0")
            self._next_monitor = now
        elif c == "e" and d1 == ord("n"):
            if d2 == ord("a"):
                for m in self._motors:
                    m.disabled = False
            elif ord("1") <= d2 <= ord("3"):
                self._motors[d2 - ord("1")].disabled = False
        elif c == "v" and d1 == ord("e") and d2 == ord("r"):
            self._outbox += encode_frame("v", self.version >> 8, self.version & 0xFF)
        elif c == "s" and d1 == ord("a") and d2 == ord("v"):
            self.saved += 1
        elif c == "Z":
            if 1 <= d1 <= 10:
                self._divider = d1
        elif c == "~":
            self._pwm_freq = (d1, d2)
        else:
            self._set_parameter(c, d1, d2)  # unknown frames are ignored, like the firmware

    def _set_parameter(self, c: str, d1: int, d2: int) -> None:
        for i, m in enumerate(self._motors):
            letters = tuning_letters(i + 1)
            t = m.tuning
            v16 = d1 * 256 + d2
            changes: dict[str, float | int] = {}
            if c == letters["kp"]:
                changes = {"kp": v16 / 100}
            elif c == letters["ki"]:
                changes = {"ki": v16 / 100}
            elif c == letters["kd"]:
                changes = {"kd": v16 / 100}
            elif c == letters["ks"]:
                changes = {"ks": v16}
            elif c == letters["pwm"]:
                changes = {"pwm_min": d1, "pwm_max": d2}
            elif c == letters["limits"]:
                changes = {"cutoff_min": d1, "clip_min": d2}
            elif c == letters["deadzone"]:
                changes = {"dead_zone": d1, "pwm_rev": d2}
            if changes:
                fields = {
                    "kp": t.kp,
                    "ki": t.ki,
                    "kd": t.kd,
                    "ks": t.ks,
                    "pwm_min": t.pwm_min,
                    "pwm_max": t.pwm_max,
                    "cutoff_min": t.cutoff_min,
                    "clip_min": t.clip_min,
                    "dead_zone": t.dead_zone,
                    "pwm_rev": t.pwm_rev,
                }
                fields.update(changes)
                m.tuning = MotorTuning(**fields)
                m.target = self._clip(m, m.target)
                return

    def _read_reply(self, letter: str) -> bytes:
        if letter in "ABC":
            return self._position_reply("ABC".index(letter) + 1)
        if letter in "abc":
            return self._status_reply("abc".index(letter) + 1)
        if letter == "Z":
            now = self._clock()
            loops = min(0xFFFF, int((now - self._pid_loops_at_read) * PID_RATE_HZ / self._divider))
            self._pid_loops_at_read = now
            return encode_frame("Z", loops >> 8, loops & 0xFF)
        if letter == "~":
            return encode_frame("~", *self._pwm_freq)
        if letter == "Y":
            return encode_frame("Y", 0, 0)
        for i, m in enumerate(self._motors):
            letters = tuning_letters(i + 1)
            t = m.tuning
            values = {
                letters["kp"]: round(t.kp * 100),
                letters["ki"]: round(t.ki * 100),
                letters["kd"]: round(t.kd * 100),
                letters["ks"]: t.ks,
            }
            if letter in values:
                v = values[letter]
                return encode_frame(letter, v >> 8, v & 0xFF)
            pairs = {
                letters["pwm"]: (t.pwm_min, t.pwm_max),
                letters["limits"]: (t.cutoff_min, t.clip_min),
                letters["deadzone"]: (t.dead_zone, t.pwm_rev),
            }
            if letter in pairs:
                return encode_frame(letter, *pairs[letter])
        return b""  # unknown read: the firmware answers nothing


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="SMC3 emulator on a pseudo-terminal")
    parser.add_argument("--link", required=True, help="symlink path the host opens (re-pointed on replug)")
    parser.add_argument("--initial-counts", type=float, nargs=3, default=(512, 512, 512), metavar="N")
    parser.add_argument("--speed", type=float, default=1200.0, help="motor speed in counts/s")
    parser.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until signalled)")
    args = parser.parse_args(argv)
    emulator = Smc3Emulator(args.link, initial_counts=args.initial_counts, speed_counts_s=args.speed)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    with emulator:
        print(f"SMC3 emulator: {emulator.link_path} -> {emulator.slave_name}", flush=True)
        done.wait(args.duration or None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
