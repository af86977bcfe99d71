"""Logging set-up shared by every drivesim process: one line per record, naming the process."""

from __future__ import annotations

import logging
import os
import sys


def setup_logging(name: str, level: str | None = None) -> None:
    chosen = (level or os.environ.get("DRIVESIM_LOG", "INFO")).upper()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, chosen, logging.INFO))
