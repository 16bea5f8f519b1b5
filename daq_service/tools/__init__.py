"""Tools around the service, off its hot path: the fault campaign."""
