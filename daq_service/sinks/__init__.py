"""Where readings go. A sink never blocks acquisition: each runs behind its own bounded queue."""

from daq_service.sinks.base import LatestValue, Sink, SinkRunner

__all__ = ["LatestValue", "Sink", "SinkRunner"]
