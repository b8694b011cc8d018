"""Offline programs: gain-table generation (JSON + C header) and the host-side constrained MPC."""
