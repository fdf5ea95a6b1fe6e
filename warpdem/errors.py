"""Errors raised by warpdem."""


class SimulationUnstableError(RuntimeError):
    """A simulation went unstable (non-finite state, runaway overlap or speed); the message says
    which particle, where, when and what to change."""


class CapacityError(RuntimeError):
    """A fixed-size per-particle row (contacts, neighbours) overflowed; the message gives the size needed."""
