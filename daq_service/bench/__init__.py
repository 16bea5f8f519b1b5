"""The bench: its tare, calibrations and experiments, and the one controller that owns them."""
