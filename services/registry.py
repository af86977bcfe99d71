"""Which services exist and where their cores live.

A service is named here by the import path of its :class:`~drivesim.common.runtime.Core`.
``drivesim run`` also accepts ``module:Class`` directly, for a lab's own service.
"""

from __future__ import annotations

from drivesim.common.plugins import load_class
from drivesim.common.runtime import Core

SERVICES: dict[str, str] = {
    "physics": "drivesim.services.physics.service:PhysicsService",
    "platform": "drivesim.services.platform.service:PlatformService",
    "emulator": "drivesim.services.platform.emulator_service:EmulatorService",
    "input": "drivesim.services.input.service:InputService",
    "cueing": "drivesim.services.cueing.service:CueingService",
    "recorder": "drivesim.services.recorder.service:RecorderService",
    "experiment": "drivesim.services.experiment.service:ExperimentService",
    "viewer": "drivesim.services.viewer.service:ViewerService",
    "telemetry": "drivesim.services.telemetry.service:TelemetryService",
    "foxglove": "drivesim.services.foxglove.service:FoxgloveService",
    "lsl": "drivesim.services.lsl.service:LslService",
}


def load_core_class(name: str) -> type[Core]:
    """Resolve a registered service name, or a ``module:Class`` path, to its core class."""
    return load_class(name, SERVICES, Core, "service")
