"""Linux evdev backend: ``/dev/input/event*`` read directly with ``struct`` and ``fcntl``.

Each record is the kernel's 24-byte ``struct input_event`` (``llHHi``: seconds, microseconds,
type, code, value, on 64-bit Linux). Changes are collected until ``EV_SYN``/``SYN_REPORT`` and
applied as one group, stamped with that report's time; after ``SYN_DROPPED`` the group is
discarded and the state re-read from the device.

Force feedback uses the kernel's ``EVIOCSFF`` upload (a ``struct ff_effect`` built with
ctypes) and ``EV_FF`` play events written to the node, best first: a periodic sine effect;
a constant force alternated at the vibration frequency (the G920's driver offers only
``FF_CONSTANT``); the rumble effect of game controllers. A pipe or FIFO (tests, replays) has
no ioctls, so it reads fine and reports ``force_feedback = none``.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import glob
import logging
import os
import stat
import struct
from typing import Any

from drivesim.services.input.processing import DeviceReading, rumble_split, square_wave
from drivesim.services.input.profile import MappingProfile

log = logging.getLogger("drivesim.input.evdev")

INPUT_EVENT = struct.Struct("llHHi")
EV_SYN, EV_KEY, EV_ABS, EV_FF = 0x00, 0x01, 0x03, 0x15
SYN_REPORT, SYN_DROPPED = 0, 3
FF_RUMBLE, FF_PERIODIC, FF_CONSTANT, FF_SINE, FF_GAIN = 0x50, 0x51, 0x52, 0x5A, 0x60
FF_MAX = 0x7F
KEY_MAX = 0x2FF
READ_RECORDS = 64


# ioctl numbers from linux/ioctl.h: dir << 30 | size << 16 | type << 8 | nr
def _ioc(direction: int, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord("E") << 8) | nr


_READ, _WRITE = 2, 1


def eviocgname(length: int) -> int:
    return _ioc(_READ, 0x06, length)


def eviocgbit(ev_type: int, length: int) -> int:
    return _ioc(_READ, 0x20 + ev_type, length)


def eviocgkey(length: int) -> int:
    return _ioc(_READ, 0x18, length)


def eviocgabs(code: int) -> int:
    return _ioc(_READ, 0x40 + code, ABS_INFO.size)


ABS_INFO = struct.Struct("iiiiii")  # value, minimum, maximum, fuzz, flat, resolution


class FfTrigger(ctypes.Structure):
    _fields_ = [("button", ctypes.c_uint16), ("interval", ctypes.c_uint16)]


class FfReplay(ctypes.Structure):
    _fields_ = [("length", ctypes.c_uint16), ("delay", ctypes.c_uint16)]


class FfEnvelope(ctypes.Structure):
    _fields_ = [
        ("attack_length", ctypes.c_uint16),
        ("attack_level", ctypes.c_uint16),
        ("fade_length", ctypes.c_uint16),
        ("fade_level", ctypes.c_uint16),
    ]


class FfConstant(ctypes.Structure):
    _fields_ = [("level", ctypes.c_int16), ("envelope", FfEnvelope)]


class FfPeriodic(ctypes.Structure):
    _fields_ = [
        ("waveform", ctypes.c_uint16),
        ("period", ctypes.c_uint16),
        ("magnitude", ctypes.c_int16),
        ("offset", ctypes.c_int16),
        ("phase", ctypes.c_uint16),
        ("envelope", FfEnvelope),
        ("custom_len", ctypes.c_uint32),
        ("custom_data", ctypes.c_void_p),
    ]


class FfRumble(ctypes.Structure):
    _fields_ = [("strong_magnitude", ctypes.c_uint16), ("weak_magnitude", ctypes.c_uint16)]


class FfConditionPair(ctypes.Structure):
    # Only here so the union has the kernel's size (two ff_condition_effect of 12 bytes).
    _fields_ = [("raw", ctypes.c_uint16 * 12)]


class FfUnion(ctypes.Union):
    _fields_ = [
        ("constant", FfConstant),
        ("periodic", FfPeriodic),
        ("rumble", FfRumble),
        ("condition", FfConditionPair),
    ]


class FfEffect(ctypes.Structure):
    """linux/input.h ``struct ff_effect`` (48 bytes on 64-bit)."""

    _fields_ = [
        ("type", ctypes.c_uint16),
        ("id", ctypes.c_int16),
        ("direction", ctypes.c_uint16),
        ("trigger", FfTrigger),
        ("replay", FfReplay),
        ("u", FfUnion),
    ]


EVIOCSFF = _ioc(_WRITE, 0x80, ctypes.sizeof(FfEffect))
EVIOCRMFF = _ioc(_WRITE, 0x81, ctypes.sizeof(ctypes.c_int))
DIRECTION_RIGHT = 0xC000  # ff_effect.direction: 0x4000 left, 0xC000 right (force on the rim)


def _bit(bits: bytes | bytearray, n: int) -> bool:
    return len(bits) > n // 8 and bool(bits[n // 8] & (1 << (n % 8)))


def device_name(fd: int) -> str:
    buf = bytearray(256)
    try:
        fcntl.ioctl(fd, eviocgname(len(buf)), buf, True)
    except OSError:
        return ""
    return buf.split(b"\0", 1)[0].decode(errors="replace")


def find_device(profile: MappingProfile, pattern: str = "/dev/input/event*") -> str | None:
    """The first evdev node whose name the profile matches."""
    for path in sorted(glob.glob(pattern), key=lambda p: (len(p), p)):
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            name = device_name(fd)
        finally:
            os.close(fd)
        if name and profile.matches(name):
            return path
    return None


class EvdevBackend:
    name = "evdev"

    def __init__(self, profile: MappingProfile, device: str = "", reconnect_interval_s: float = 1.0) -> None:
        self.profile = profile
        self.device = device
        self.reconnect_interval_ns = int(reconnect_interval_s * 1e9)
        self.fd: int | None = None
        self.path = ""
        self.device_name = ""
        self.ff_mode = "none"  # sine | constant | rumble | none
        self.connects = 0
        self.groups = 0
        self.dropped_groups = 0
        self._buffer = b""
        self._axes: dict[int, int] = {}
        self._keys: set[int] = set()
        self._pending_axes: dict[int, int] = {}
        self._pending_keys: dict[int, bool] = {}
        self._discarding = False
        self._stamp_ns = 0
        self._next_attempt_ns = 0
        self._fault = "not opened"
        self._confirmed = False
        self._effect_id = -1
        self._vibration = (0.0, 0.0)
        self._rumble_band = (0.0, 1.0)
        self._constant_level = 0.0

    # ------------------------------------------------------------ connection

    def open(self, now_ns: int) -> None:
        self._try_connect(now_ns)

    def _rest_state(self) -> None:
        """Until the device says otherwise: wheel centred, pedals released."""
        self._axes.clear()
        for b in (self.profile.steering, self.profile.throttle, self.profile.brake, self.profile.pedals):
            if b is None or "evdev" not in b.sources:
                continue
            src = b.sources["evdev"]
            if b is self.profile.steering:
                self._axes[src.axis] = (src.low + src.high) // 2
            else:
                self._axes[src.axis] = src.low if src.centre is None else src.centre
        self._keys.clear()

    def _try_connect(self, now_ns: int) -> bool:
        self._next_attempt_ns = now_ns + self.reconnect_interval_ns
        path = self.device or find_device(self.profile)
        if not path:
            self._fault = f"no evdev device matching profile {self.profile.name}"
            return False
        try:
            is_char = stat.S_ISCHR(os.stat(path).st_mode)
            # A real node is opened read-write for force feedback. A FIFO only for reading:
            # holding its write end would hide the writer going away.
            flags = (os.O_RDWR if is_char else os.O_RDONLY) | os.O_NONBLOCK
            try:
                fd = os.open(path, flags)
            except PermissionError:
                fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as exc:
            self._fault = f"cannot open {path}: {exc.strerror}"
            return False
        self.fd, self.path = fd, path
        self.device_name = device_name(fd) or os.path.basename(path)
        self._buffer = b""
        self._pending_axes.clear()
        self._pending_keys.clear()
        self._discarding = False
        self._confirmed = False  # a FIFO opens without a writer; the first read tells
        self._rest_state()
        self._read_device_state()
        self._setup_feedback()
        return True

    def _read_device_state(self) -> None:
        """The device's current axes and keys (after connect and SYN_DROPPED); not on a FIFO."""
        assert self.fd is not None
        for code in self.profile.axes_used("evdev"):
            buf = bytearray(ABS_INFO.size)
            try:
                fcntl.ioctl(self.fd, eviocgabs(code), buf, True)
            except OSError:
                return
            self._axes[code] = ABS_INFO.unpack(buf)[0]
        keys = bytearray(KEY_MAX // 8 + 1)
        try:
            fcntl.ioctl(self.fd, eviocgkey(len(keys)), keys, True)
        except OSError:
            return
        self._keys = {k for k in range(KEY_MAX + 1) if _bit(bytes(keys), k)}

    def _setup_feedback(self) -> None:
        assert self.fd is not None
        self.ff_mode = "none"
        self._effect_id = -1
        bits = bytearray(FF_MAX // 8 + 1)
        try:
            fcntl.ioctl(self.fd, eviocgbit(EV_FF, len(bits)), bits, True)
        except OSError:
            return
        if _bit(bits, FF_PERIODIC) and _bit(bits, FF_SINE):
            self.ff_mode = "sine"
        elif _bit(bits, FF_CONSTANT):
            self.ff_mode = "constant"
        elif _bit(bits, FF_RUMBLE):
            self.ff_mode = "rumble"

    def _disconnect(self, why: str) -> None:
        if self.fd is not None:
            os.close(self.fd)
        if self._confirmed:
            log.warning("evdev %s: %s", self.path, why)
        self.fd = None
        self._confirmed = False
        self.ff_mode = "none"
        self._fault = why

    def close(self) -> None:
        if self.fd is not None:
            self.vibrate(0.0, 0.0, 0)
            self._disconnect("closed")

    # ------------------------------------------------------------ reading

    def poll(self, now_ns: int) -> DeviceReading:
        if self.fd is None and now_ns >= self._next_attempt_ns:
            self._try_connect(now_ns)
        if self.fd is not None:
            self._read_available()
        if self.fd is None or not self._confirmed:
            return DeviceReading(connected=False, fault=self._fault)
        if self.ff_mode == "constant":
            self._update_constant(now_ns)
        return DeviceReading(connected=True, axes=dict(self._axes), buttons=set(self._keys), stamp_ns=self._stamp_ns)

    def _read_available(self) -> None:
        assert self.fd is not None
        while self.fd is not None:
            try:
                chunk = os.read(self.fd, INPUT_EVENT.size * READ_RECORDS)
            except BlockingIOError:
                if not self._confirmed:
                    self._confirmed = True
                    self._fault = ""
                    self.connects += 1
                    log.info("evdev %s %r connected (force feedback: %s)", self.path, self.device_name, self.ff_mode)
                return
            except OSError as exc:
                self._disconnect("device unplugged" if exc.errno == errno.ENODEV else f"read failed: {exc.strerror}")
                return
            if not chunk:
                self._disconnect("device unplugged (end of stream)")
                return
            if not self._confirmed:
                self._confirmed = True
                self._fault = ""
                self.connects += 1
            self._buffer += chunk
            whole = len(self._buffer) - len(self._buffer) % INPUT_EVENT.size
            for record in INPUT_EVENT.iter_unpack(self._buffer[:whole]):
                self._apply(*record)
            self._buffer = self._buffer[whole:]

    def _apply(self, sec: int, usec: int, ev_type: int, code: int, value: int) -> None:
        if ev_type == EV_SYN:
            if code == SYN_DROPPED:
                # The kernel's buffer overran: what we hold is incomplete. Drop it up to and
                # including the next report, then take the device's state.
                self._discarding = True
                self._pending_axes.clear()
                self._pending_keys.clear()
                self.dropped_groups += 1
            elif code == SYN_REPORT:
                if self._discarding:
                    self._discarding = False
                    self._read_device_state()
                else:
                    self._axes.update(self._pending_axes)
                    for key, down in self._pending_keys.items():
                        if down:
                            self._keys.add(key)
                        else:
                            self._keys.discard(key)
                    self._stamp_ns = sec * 1_000_000_000 + usec * 1_000
                    self.groups += 1
                self._pending_axes.clear()
                self._pending_keys.clear()
            return
        if self._discarding:
            return
        if ev_type == EV_ABS:
            self._pending_axes[code] = value
        elif ev_type == EV_KEY:
            self._pending_keys[code] = value != 0  # 1 press, 2 autorepeat, 0 release

    # ------------------------------------------------------------ force feedback

    def set_rumble_band(self, band_hz: tuple[float, float]) -> None:
        self._rumble_band = band_hz

    def vibrate(self, frequency_hz: float, magnitude: float, now_ns: int) -> None:
        self._vibration = (frequency_hz, magnitude)
        if self.fd is None or self.ff_mode == "none":
            return
        if self.ff_mode == "sine":
            effect = self._effect(FF_PERIODIC)
            effect.u.periodic.waveform = FF_SINE
            effect.u.periodic.period = max(1, min(0xFFFF, round(1000.0 / frequency_hz))) if frequency_hz > 0 else 1000
            effect.u.periodic.magnitude = round(min(1.0, max(0.0, magnitude)) * 0x7FFF)
            self._upload(effect)
        elif self.ff_mode == "rumble":
            low, high = rumble_split(frequency_hz, magnitude, self._rumble_band)
            effect = self._effect(FF_RUMBLE)
            effect.u.rumble.strong_magnitude = round(low * 0xFFFF)
            effect.u.rumble.weak_magnitude = round(high * 0xFFFF)
            self._upload(effect)

    def _update_constant(self, now_ns: int) -> None:
        level = square_wave(*self._vibration, now_ns / 1e9)
        if level == self._constant_level:
            return
        self._constant_level = level
        effect = self._effect(FF_CONSTANT)
        effect.u.constant.level = round(level * 0x7FFF)
        self._upload(effect)

    def _effect(self, kind: int) -> FfEffect:
        effect = FfEffect()
        effect.type = kind
        effect.id = self._effect_id  # -1: a new effect; otherwise update it in place
        effect.direction = DIRECTION_RIGHT
        return effect

    def _upload(self, effect: FfEffect) -> None:
        assert self.fd is not None
        buf = bytearray(bytes(effect))
        try:
            fcntl.ioctl(self.fd, EVIOCSFF, buf, True)
        except OSError as exc:
            log.warning("evdev %s: force feedback upload failed (%s); turning it off", self.path, exc.strerror)
            self.ff_mode = "none"
            return
        new = self._effect_id < 0
        self._effect_id = FfEffect.from_buffer(buf).id
        if new:
            os.write(self.fd, INPUT_EVENT.pack(0, 0, EV_FF, self._effect_id, 1))  # play, once, for its length

    def detail(self) -> dict[str, Any]:
        return {
            "device": self.device_name,
            "path": self.path,
            "force_feedback": self.ff_mode,
            "connects": self.connects,
            "groups": self.groups,
            "dropped_groups": self.dropped_groups,
        }
