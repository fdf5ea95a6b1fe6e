"""The restitution tables' integration (kernels/restitution.py) against the clipped linear impact's
closed form, and the tables' shape."""

import numpy as np
import warp as wp

from warpdem.contact_models import RESTITUTION_TABLE_STEP, _restitution_table, calibrated_damping
from warpdem.kernels.restitution import clipped_impact_rebound


def _rebound(damping, hertz):
    c = wp.array(np.asarray(damping, dtype=np.float64), dtype=wp.float64, device="cpu")
    out = wp.empty(len(damping), dtype=wp.float64, device="cpu")
    wp.launch(clipped_impact_rebound, dim=len(damping), device="cpu",
              inputs=[c, int(hertz), RESTITUTION_TABLE_STEP, 200_000, out])
    return out.numpy()


def clipped_linear_restitution(c):
    """y'' = -max(0, y + c y'), y(0) = 0, y'(0) = 1, c < 2: y = exp(-c t / 2) sin(w t) / w with
    w = sqrt(1 - c^2 / 4) until the force y + c y' is zero at w t = pi - atan2(c w, 1 - c^2 / 2);
    then the body leaves at that speed (Schwager & Poeschel 2007, Phys. Rev. E 75, 051304)."""
    c = np.asarray(c, dtype=np.float64)
    w = np.sqrt(1.0 - c * c / 4.0)
    theta = np.pi - np.arctan2(c * w, 1.0 - c * c / 2.0)
    return -np.exp(-c * theta / (2.0 * w)) * (np.cos(theta) - c / (2.0 * w) * np.sin(theta))


def test_linear_rebound_matches_the_clipped_closed_form():
    c = np.array([0.0, 0.05, 0.3, 0.8, 1.2, np.sqrt(2.0), 1.6, 1.9, 1.99])
    np.testing.assert_allclose(_rebound(c, hertz=False), clipped_linear_restitution(c), rtol=5e-6)


def test_elastic_hertz_rebounds_at_the_impact_speed():
    np.testing.assert_allclose(_rebound([0.0], hertz=True), [1.0], rtol=1e-5)


def test_tables_fall_monotonically_and_invert():
    for law in ("hertz", "linear"):
        c, e = _restitution_table(law)
        assert len(c) == 200, law  # every damping value of the table came back
        assert np.all(np.diff(e) < 0.0), law
        assert e[0] > 0.99999 and e[-1] < 0.05, law
        for target in (0.9, 0.5, 0.2):
            damping = calibrated_damping(target, law)
            # the damping found rebounds at the target (interpolation in log e between table rows)
            assert abs(_rebound([damping], hertz=law == "hertz")[0] / target - 1.0) < 2e-3, (law, target)
