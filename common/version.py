"""The installed drivesim version (one source: the package metadata)."""

from importlib.metadata import PackageNotFoundError, version

try:
    VERSION = version("drivesim")
except PackageNotFoundError:  # running from a source tree that was never installed
    VERSION = "0.0.0+unknown"
