"""Delay margins, characteristic roots, RFDE simulation, log reading and checking.

Depends on `vehicles` for the joint-system matrices; never on `sitl` or `comms`.
"""
