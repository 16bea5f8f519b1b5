"""The acquisition service: drivers -> estimators -> sinks (zenoh, the API's latest value)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("miri-daq")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
