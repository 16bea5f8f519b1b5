"""Recordings: MCAP files written as the service runs (``recorder``), and read back to re-process
them or to stream them as a device (``replay``; the driver is ``drivers.mcap_replay``)."""
