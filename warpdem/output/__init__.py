"""Results users can open: HDF5 run files (+ XDMF for ParaView), USD frames, and the Recorder
that drives a Simulation frame by frame. Layout and protocols: docs/results.md.

USD needs usd-core (``pxr``), imported only when a USD file is written.
"""

from .fields import CONTACT_FIELDS, CONTACT_KINDS, PARTICLE_FIELDS, contact_frame, particle_frame
from .hdf5 import Frame, HDF5Writer, RunFile, partial_path, run_metadata
from .recorder import Progress, Recorder
from .xdmf import write_xdmf


def __getattr__(name):
    if name == "USDWriter":
        from .usd import USDWriter

        return USDWriter
    raise AttributeError(name)


__all__ = ["CONTACT_FIELDS", "CONTACT_KINDS", "PARTICLE_FIELDS", "Frame", "HDF5Writer", "Progress", "Recorder",
           "RunFile", "USDWriter", "contact_frame", "partial_path", "particle_frame", "run_metadata", "write_xdmf"]
