"""The motor-board firmware: integer fixed-point control core (no I/O, every buffer allocated at
construction) and thin I/O shells around it."""
