"""Slots of the device-side alarm array that the watchdog reads once per ``Simulation.step`` call.

Kernels write with atomics, so no host synchronisation happens between substeps.
"""

import warp as wp

ALARM_UNSTABLE = wp.constant(0)
"""atomic_min: first particle with a non-finite state or a speed above the limit."""
ALARM_OVERLAP = wp.constant(1)
"""atomic_min: first particle whose deepest overlap exceeds the limit (fraction of radius)."""
ALARM_CONTACT_OVERFLOW = wp.constant(2)
"""atomic_max: contact count (particles and planes) of a particle whose contacts did not fit its contact row."""
ALARM_NEIGHBOR_OVERFLOW = wp.constant(3)
"""atomic_max: neighbour count that did not fit a neighbour row."""
ALARM_MESH_FACE_OVERFLOW = wp.constant(4)
"""atomic_max: triangles of one wall near one sphere beyond what a step considers (kernels/mesh.py)."""
ALARM_MESH_CANDIDATE_OVERFLOW = wp.constant(5)
"""atomic_max: candidate triangles of a particle that did not fit its mesh candidate row (kernels/mesh.py)."""
ALARM_COUNT = 6
ALARM_MIN_SLOTS = 2
"""Slots 0 .. ALARM_MIN_SLOTS - 1 take atomic_min (a particle index), the others atomic_max."""
NO_PARTICLE = 2147483647
"""Initial value of the atomic_min slots."""
