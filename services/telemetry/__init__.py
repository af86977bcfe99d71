"""Telemetry sources: another simulator's UDP stream in place of the built-in physics."""
