"""Errors raised by warpdem."""


class SimulationUnstableError(RuntimeError):
    """A simulation went unstable (non-finite state, runaway overlap or speed); the message says
    which particle, where, when and what to change.

    Attributes (None where unknown): ``particle`` (index), ``position`` [m] (3,), ``time`` [s]
    (end of the chunk of steps in which it happened), ``cause`` (text), ``last_good_time`` [s]
    (the simulation was put back to this state), ``checkpoint`` (path of the checkpoint written
    of that state, if ``failure_checkpoint`` was set).
    """

    def __init__(self, message: str, *, particle=None, position=None, time=None, cause=None,
                 last_good_time=None, checkpoint=None):
        super().__init__(message)
        self.particle = particle
        self.position = position
        self.time = time
        self.cause = cause
        self.last_good_time = last_good_time
        self.checkpoint = checkpoint


class CapacityError(RuntimeError):
    """A fixed-size per-particle row (contacts, neighbours) overflowed; the message gives the size needed."""
