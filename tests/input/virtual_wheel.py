"""A virtual joystick inside SDL itself (SDL_JoystickAttachVirtualEx): a real SDL device that
the SDL backend opens like any wheel, with a Rumble callback that records every request."""

from __future__ import annotations

import ctypes
from typing import Any

from drivesim.services.input.sdl_backend import sdl

_RUMBLE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_uint16, ctypes.c_uint16)


class VirtualWheel:
    def __init__(
        self, name: str = "Logitech G920 Driving Force Racing Wheel (virtual)", axes: int = 4, buttons: int = 20
    ):
        self.s: Any = sdl()
        self.name = name
        self.naxes, self.nbuttons = axes, buttons
        self.rumbles: list[tuple[int, int]] = []
        # Keep the callback object alive as long as SDL may call it.
        self._callback = _RUMBLE(self._on_rumble)
        self.joystick: Any = None
        self.index = -1
        self.attach()

    def _on_rumble(self, _userdata: Any, low: int, high: int) -> int:
        self.rumbles.append((low, high))
        return 0

    def attach(self) -> None:
        s = self.s
        desc = s.SDL_VirtualJoystickDesc()
        desc.version = s.SDL_VIRTUAL_JOYSTICK_DESC_VERSION
        desc.type = s.SDL_JOYSTICK_TYPE_WHEEL
        desc.naxes, desc.nbuttons = self.naxes, self.nbuttons
        desc.vendor_id, desc.product_id = 0x046D, 0xC262
        desc.name = self.name.encode()
        desc.Rumble = ctypes.cast(self._callback, type(desc.Rumble))
        self.index = s.SDL_JoystickAttachVirtualEx(ctypes.byref(desc))
        assert self.index >= 0, s.SDL_GetError()
        self.joystick = s.SDL_JoystickOpen(self.index)
        assert self.joystick, s.SDL_GetError()
        self.instance_id = s.SDL_JoystickInstanceID(self.joystick)
        # At rest like a G920: wheel centred, pedals released (inverted axes: +32767).
        self.set_axes({0: 0, 1: 32767, 2: 32767, 3: 32767})

    def set_axes(self, values: dict[int, int]) -> None:
        for axis, value in values.items():
            assert self.s.SDL_JoystickSetVirtualAxis(self.joystick, axis, value) == 0
        self.s.SDL_JoystickUpdate()

    def set_buttons(self, pressed: set[int]) -> None:
        for b in range(self.nbuttons):
            assert self.s.SDL_JoystickSetVirtualButton(self.joystick, b, 1 if b in pressed else 0) == 0
        self.s.SDL_JoystickUpdate()

    def detach(self) -> None:
        s = self.s
        if self.joystick is None:
            return
        # The device index of our instance may have moved if other virtual sticks came and went.
        for i in range(s.SDL_NumJoysticks()):
            if s.SDL_JoystickGetDeviceInstanceID(i) == self.instance_id:
                s.SDL_JoystickClose(self.joystick)
                assert s.SDL_JoystickDetachVirtual(i) == 0, s.SDL_GetError()
                break
        self.joystick = None
