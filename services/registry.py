"""Which services exist and where their cores live.

A service is named here by the import path of its :class:`~drivesim.common.runtime.Core`.
``drivesim run`` also accepts ``module:Class`` directly, for a lab's own service.
"""

from __future__ import annotations

import importlib

from drivesim.common.runtime import Core

SERVICES: dict[str, str] = {
    "physics": "drivesim.services.physics.service:PhysicsService",
    "platform": "drivesim.services.platform.service:PlatformService",
    "emulator": "drivesim.services.platform.emulator_service:EmulatorService",
    "input": "drivesim.services.input.service:InputService",
    "cueing": "drivesim.services.cueing.service:CueingService",
    "recorder": "drivesim.services.recorder.service:RecorderService",
    "experiment": "drivesim.services.experiment.service:ExperimentService",
}


def load_core_class(name: str) -> type[Core]:
    """Resolve a registered service name, or a ``module:Class`` path, to its core class."""
    path = SERVICES.get(name, name)
    if ":" not in path:
        known = ", ".join(sorted(SERVICES)) or "none yet"
        raise LookupError(f"no service named {name!r} (known: {known}); or give module:Class")
    module_name, _, attr = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise LookupError(f"cannot import {module_name!r} for service {name!r}: {exc}") from None
    cls = getattr(module, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, Core)):
        raise LookupError(f"{path} is not a drivesim Core class")
    return cls
