"""Binary sample frames over any pyserial URL or device path."""
