"""The contact kernel's packed partner records (``PACKED_GATHER``) change no result: the same
values, copied exactly, through the same arithmetic."""

import numpy as np
import pytest

import warpdem.solver as solver_module
from test_cell_list import settling_box


@pytest.mark.parametrize("skin", [0.0, 0.4])
def test_packed_partner_records_give_the_same_steps(device, skin, monkeypatch):
    """The settling box (EPSD rolling, the ledger, six planes) over 6,000 steps, with the partner
    read from the separate arrays and from the packed records: positions, spins and dissipated
    energy equal bit for bit."""
    kind = "cuda" if device.startswith("cuda") else "cpu"
    runs = []
    for packed in (False, True):
        monkeypatch.setitem(solver_module.PACKED_GATHER, kind, packed)
        sim = settling_box(device, skin)
        assert sim.solver.packed_gather == packed
        assert sim.solver.gather.pose.shape[0] == (sim.model.particle_count if packed else 0)
        sim.step(6000)
        runs.append((sim.state.positions.numpy(), sim.state.angular_velocities.numpy(),
                     sim.state.dissipated.numpy(), sim.contacts()))
    (x0, w0, e0, c0), (x1, w1, e1, c1) = runs
    assert len(c0.first) > 40  # the spheres are in contact
    assert np.array_equal(x0, x1) and np.array_equal(w0, w1) and np.array_equal(e0, e1)
