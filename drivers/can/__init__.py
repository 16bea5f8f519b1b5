"""CAN: the bench's frames (``miri.dbc``), a cycle assembler, and a driver on any python-can bus."""
