"""The clipped impact's rebound speed, for the contact models' restitution tables.

Both normal laws, scaled, move an impact by y'' = -max(0, f(y) + c g(y) y') with y(0) = 0 and
y'(0) = 1 (f = y, g = 1 for the linear spring-dashpot; f = y^(3/2), g = y^(1/4) for Hertz; see
``warpdem.contact_models``). The rebound speed -y' where y comes back to 0 is the restitution of
damping c. One thread integrates one c by fourth-order Runge-Kutta in float64.
"""

import warp as wp


@wp.func
def clipped_impact_acceleration(y: wp.float64, v: wp.float64, damping: wp.float64, hertz: wp.int32):
    """y'' of the scaled impact at overlap y and overlap rate v (the force never pulls)."""
    overlap = wp.max(y, wp.float64(0.0))
    force = overlap
    weight = wp.float64(1.0)
    if hertz != 0:
        root = wp.sqrt(overlap)
        force = overlap * root
        weight = wp.sqrt(root)
    return -wp.max(force + damping * weight * v, wp.float64(0.0))


@wp.kernel(enable_backward=False)
def clipped_impact_rebound(
    damping: wp.array(dtype=wp.float64),
    hertz: wp.int32,
    step: wp.float64,
    max_steps: wp.int32,
    rebound: wp.array(dtype=wp.float64),
):
    """``rebound[i]``: the rebound speed of damping ``damping[i]`` (RK4 of step ``step``, the
    crossing of y = 0 interpolated linearly within the step); -1 where it has not come back
    within ``max_steps`` steps."""
    i = wp.tid()
    c = damping[i]
    h = step
    half = wp.float64(0.5) * h
    sixth = h / wp.float64(6.0)
    two = wp.float64(2.0)
    y = wp.float64(0.0)
    v = wp.float64(1.0)
    rebound[i] = wp.float64(-1.0)
    for _ in range(max_steps):
        k1y = v
        k1v = clipped_impact_acceleration(y, v, c, hertz)
        k2y = v + half * k1v
        k2v = clipped_impact_acceleration(y + half * k1y, v + half * k1v, c, hertz)
        k3y = v + half * k2v
        k3v = clipped_impact_acceleration(y + half * k2y, v + half * k2v, c, hertz)
        k4y = v + h * k3v
        k4v = clipped_impact_acceleration(y + h * k3y, v + h * k3v, c, hertz)
        y_new = y + sixth * (k1y + two * k2y + two * k3y + k4y)
        v_new = v + sixth * (k1v + two * k2v + two * k3v + k4v)
        if y_new <= wp.float64(0.0) and y > wp.float64(0.0):
            fraction = y / wp.max(y - y_new, wp.float64(1.0e-300))
            rebound[i] = -(v + fraction * (v_new - v))
            return
        y = y_new
        v = v_new
