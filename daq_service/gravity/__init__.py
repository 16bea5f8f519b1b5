"""Gravity in the base's frame B at every sample: where the base's orientation comes from."""
