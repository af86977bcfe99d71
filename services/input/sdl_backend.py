"""SDL2 backend (pysdl2 with the bundled library): any wheel, joystick or game controller.

SDL runs headless: the video driver is the dummy one and only the joystick, haptic and event
subsystems are started. Background events are allowed (no window will ever have focus) and
SDL's own signal handlers are off, so SIGTERM still reaches the service shell.

Force feedback, best first: a haptic sine effect; a haptic constant force alternated at the
vibration frequency (what a G920 offers on Linux); the joystick's rumble motors.
"""

from __future__ import annotations

import ctypes
import logging
import os
import time
from collections.abc import Callable
from typing import Any

from drivesim.services.input.processing import DeviceReading, rumble_split, square_wave
from drivesim.services.input.profile import MappingProfile

log = logging.getLogger("drivesim.input.sdl")

_sdl: Any = None


def sdl() -> Any:
    """The sdl2 module, with SDL initialised headless (once per process)."""
    global _sdl
    if _sdl is not None:
        return _sdl
    os.environ["SDL_VIDEODRIVER"] = "dummy"  # never a window, even where a display exists
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pysdl2-dll announces itself with a UserWarning
        import sdl2

    sdl2.SDL_SetHint(sdl2.SDL_HINT_JOYSTICK_ALLOW_BACKGROUND_EVENTS, b"1")
    sdl2.SDL_SetHint(sdl2.SDL_HINT_NO_SIGNAL_HANDLERS, b"1")
    flags = sdl2.SDL_INIT_JOYSTICK | sdl2.SDL_INIT_EVENTS
    if sdl2.SDL_Init(flags | sdl2.SDL_INIT_HAPTIC) != 0:
        log.warning("SDL haptic unavailable (%s); rumble only", sdl2.SDL_GetError().decode(errors="replace"))
        if sdl2.SDL_Init(flags) != 0:
            raise RuntimeError(f"SDL_Init failed: {sdl2.SDL_GetError().decode(errors='replace')}")
    _sdl = sdl2
    return sdl2


def joystick_names() -> list[str]:
    s = sdl()
    s.SDL_PumpEvents()
    return [(s.SDL_JoystickNameForIndex(i) or b"").decode(errors="replace") for i in range(s.SDL_NumJoysticks())]


def pick_joystick(names: list[str], device: str, profile: MappingProfile) -> int | None:
    """Index of the joystick to use: ``device`` as an index or a name substring, or the first
    one the profile matches."""
    if device.isdigit():
        i = int(device)
        return i if i < len(names) else None
    for i, name in enumerate(names):
        if (device and device.lower() in name.lower()) or (not device and profile.matches(name)):
            return i
    return None


class SdlBackend:
    name = "sdl"

    def __init__(
        self,
        profile: MappingProfile,
        device: str = "",
        reconnect_interval_s: float = 1.0,
        rumble_hold_s: float = 0.25,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.profile = profile
        self.device = device
        self.reconnect_interval_ns = int(reconnect_interval_s * 1e9)
        self.rumble_hold_ms = max(1, int(rumble_hold_s * 1000))
        self.wall_ns = wall_ns
        self.joystick: Any = None
        self.instance_id = -1
        self.device_name = ""
        self.haptic: Any = None
        self.ff_mode = "none"  # sine | constant | rumble | none
        self._effect_id = -1
        self._next_attempt_ns = 0
        self._ticks_to_epoch_ns = 0
        self._stamp_ns = 0
        self._fault = "not opened"
        self._vibration = (0.0, 0.0)
        self._rumble_band = (0.0, 1.0)
        self._constant_sign = 0.0
        self.connects = 0

    # ------------------------------------------------------------ connection

    def open(self, now_ns: int) -> None:
        sdl()
        self._try_connect(now_ns)

    def _try_connect(self, now_ns: int) -> bool:
        s = sdl()
        self._next_attempt_ns = now_ns + self.reconnect_interval_ns
        index = pick_joystick(joystick_names(), self.device, self.profile)
        if index is None:
            want = repr(self.device) if self.device else f"matching profile {self.profile.name}"
            self._fault = f"no joystick {want}"
            return False
        joystick = s.SDL_JoystickOpen(index)
        if not joystick:
            self._fault = f"cannot open joystick {index}: {s.SDL_GetError().decode(errors='replace')}"
            return False
        self.joystick = joystick
        self.instance_id = s.SDL_JoystickInstanceID(joystick)
        self.device_name = (s.SDL_JoystickName(joystick) or b"").decode(errors="replace")
        # SDL stamps events in ms since its start; anchor that to the Unix epoch once.
        self._ticks_to_epoch_ns = self.wall_ns() - s.SDL_GetTicks64() * 1_000_000
        self._fault = ""
        self._setup_feedback()
        self.connects += 1
        log.info("SDL joystick %d %r connected (force feedback: %s)", index, self.device_name, self.ff_mode)
        return True

    def _setup_feedback(self) -> None:
        s = sdl()
        self.ff_mode = "none"
        self._effect_id = -1
        if s.SDL_WasInit(s.SDL_INIT_HAPTIC) and s.SDL_JoystickIsHaptic(self.joystick) == 1:
            haptic = s.SDL_HapticOpenFromJoystick(self.joystick)
            if haptic:
                supported = s.SDL_HapticQuery(haptic)
                if supported & s.SDL_HAPTIC_SINE:
                    self.haptic, self.ff_mode = haptic, "sine"
                elif supported & s.SDL_HAPTIC_CONSTANT:
                    self.haptic, self.ff_mode = haptic, "constant"
                else:
                    s.SDL_HapticClose(haptic)
        if self.ff_mode == "none" and s.SDL_JoystickHasRumble(self.joystick):
            self.ff_mode = "rumble"

    def _disconnect(self, why: str) -> None:
        s = sdl()
        if self.haptic:
            s.SDL_HapticClose(self.haptic)
            self.haptic = None
        if self.joystick:
            s.SDL_JoystickClose(self.joystick)
        self.joystick = None
        self.instance_id = -1
        self.ff_mode = "none"
        self._fault = why
        log.warning("SDL joystick %r: %s", self.device_name, why)

    def close(self) -> None:
        if self.joystick:
            self.vibrate(0.0, 0.0, 0)
            self._disconnect("closed")

    # ------------------------------------------------------------ reading

    def poll(self, now_ns: int) -> DeviceReading:
        s = sdl()
        event = s.SDL_Event()
        added = False
        while s.SDL_PollEvent(ctypes.byref(event)):
            t = event.type
            if t == s.SDL_JOYDEVICEREMOVED and event.jdevice.which == self.instance_id:
                self._disconnect("device unplugged")
            elif t == s.SDL_JOYDEVICEADDED:
                added = True
            elif (
                t in (s.SDL_JOYAXISMOTION, s.SDL_JOYBUTTONDOWN, s.SDL_JOYBUTTONUP, s.SDL_JOYHATMOTION)
                and event.jaxis.which == self.instance_id
            ):
                self._stamp_ns = self._ticks_to_epoch_ns + event.common.timestamp * 1_000_000
        if self.joystick and not s.SDL_JoystickGetAttached(self.joystick):
            self._disconnect("device unplugged")
        if self.joystick is None and (added or now_ns >= self._next_attempt_ns):
            self._try_connect(now_ns)
        if self.joystick is None:
            return DeviceReading(connected=False, fault=self._fault)
        js = self.joystick
        axes = {a: s.SDL_JoystickGetAxis(js, a) for a in self.profile.axes_used("sdl")}
        buttons = {b for b in range(s.SDL_JoystickNumButtons(js)) if s.SDL_JoystickGetButton(js, b)}
        if self.ff_mode == "constant":
            self._update_constant(now_ns)
        return DeviceReading(connected=True, axes=axes, buttons=buttons, stamp_ns=self._stamp_ns)

    # ------------------------------------------------------------ force feedback

    def set_rumble_band(self, band_hz: tuple[float, float]) -> None:
        self._rumble_band = band_hz

    def vibrate(self, frequency_hz: float, magnitude: float, now_ns: int) -> None:
        """Ask for this vibration; rumble requests expire after ``rumble_hold_s`` so a dead
        service does not leave the wheel buzzing."""
        s = sdl()
        self._vibration = (frequency_hz, magnitude)
        if self.joystick is None:
            return
        if self.ff_mode == "rumble":
            low, high = rumble_split(frequency_hz, magnitude, self._rumble_band)
            s.SDL_JoystickRumble(self.joystick, round(low * 0xFFFF), round(high * 0xFFFF), self.rumble_hold_ms)
        elif self.ff_mode == "sine":
            self._update_sine(frequency_hz, magnitude)

    def _update_sine(self, frequency_hz: float, magnitude: float) -> None:
        s = sdl()
        effect = s.SDL_HapticEffect()
        effect.type = s.SDL_HAPTIC_SINE
        effect.periodic.type = s.SDL_HAPTIC_SINE
        effect.periodic.direction.type = s.SDL_HAPTIC_CARTESIAN
        effect.periodic.direction.dir[0] = 1
        effect.periodic.length = s.SDL_HAPTIC_INFINITY
        effect.periodic.period = max(1, min(0xFFFF, round(1000.0 / frequency_hz))) if frequency_hz > 0 else 1000
        effect.periodic.magnitude = round(min(1.0, max(0.0, magnitude)) * 0x7FFF)
        if self._effect_id < 0:
            self._effect_id = s.SDL_HapticNewEffect(self.haptic, ctypes.byref(effect))
            if self._effect_id >= 0:
                s.SDL_HapticRunEffect(self.haptic, self._effect_id, 1)
        else:
            s.SDL_HapticUpdateEffect(self.haptic, self._effect_id, ctypes.byref(effect))

    def _update_constant(self, now_ns: int) -> None:
        s = sdl()
        level = square_wave(*self._vibration, now_ns / 1e9)
        if level == self._constant_sign:
            return  # only a change of sign needs a new effect upload
        self._constant_sign = level
        effect = s.SDL_HapticEffect()
        effect.type = s.SDL_HAPTIC_CONSTANT
        effect.constant.type = s.SDL_HAPTIC_CONSTANT
        effect.constant.direction.type = s.SDL_HAPTIC_CARTESIAN
        effect.constant.direction.dir[0] = 1
        effect.constant.length = s.SDL_HAPTIC_INFINITY
        effect.constant.level = round(level * 0x7FFF)
        if self._effect_id < 0:
            self._effect_id = s.SDL_HapticNewEffect(self.haptic, ctypes.byref(effect))
            if self._effect_id >= 0:
                s.SDL_HapticRunEffect(self.haptic, self._effect_id, 1)
        else:
            s.SDL_HapticUpdateEffect(self.haptic, self._effect_id, ctypes.byref(effect))

    def detail(self) -> dict[str, Any]:
        return {"device": self.device_name, "force_feedback": self.ff_mode, "connects": self.connects}
