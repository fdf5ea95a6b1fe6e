"""Warp kernels of warpdem (installed as ``warpdem.kernels``).

Layer 1 of the architecture: Warp only. Small ``@wp.func`` force laws (``normal``,
``tangential``, ``rolling``), the neighbour search (``neighbors``), the contact kernel
factory (``contacts``) and the integrator (``integrate``). Nothing here knows about scenes,
files or numpy.
"""
