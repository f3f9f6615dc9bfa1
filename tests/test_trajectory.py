"""Kinematic control (9)-(13): the IK follows the dig path with consistent derivatives."""
import jax.numpy as jnp
import numpy as np

from exjax import trajectory as tr


def test_path_is_smooth_and_rest_to_rest():
    path = tr.DigPath()
    t = jnp.linspace(0, path.duration, 2001)
    p, v, a = tr.path_state(path, t)
    np.testing.assert_allclose(p[0], path.points[0])
    np.testing.assert_allclose(p[-1], path.points[-1])
    np.testing.assert_allclose(v[0], 0.0, atol=1e-12)
    # the velocity is the derivative of the position
    np.testing.assert_allclose(np.gradient(np.asarray(p), np.asarray(t), axis=0)[1:-1], v[1:-1], atol=2e-3)
    assert float(jnp.min(p[:, 1])) < -2.1  # it reaches the cut depth


def test_ik_reproduces_dig_path(arm):
    path = tr.DigPath()
    ref = tr.solve_ik(arm, path, tr.mode_gamma(arm, path, "bucket"))
    err = float(jnp.abs(ref.tip_ik - ref.tip_desired).max())
    assert err < 1e-3, err  # below 1 mm along the whole path (measured: ~0.09 mm)
    dt = 1e-3
    q_int = ref.q[0] + jnp.cumsum(0.5 * (ref.qd[:-1] + ref.qd[1:]) * dt, axis=0)
    np.testing.assert_allclose(q_int, ref.q[1:], atol=1e-4)
    qd_int = ref.qd[0] + jnp.cumsum(0.5 * (ref.qdd[:-1] + ref.qdd[1:]) * dt, axis=0)
    np.testing.assert_allclose(qd_int, ref.qd[1:], atol=5e-3)


def test_modes_prioritise_joints(arm):
    path = tr.DigPath()
    span = {}
    for mode in ("bucket", "stick"):
        q = tr.solve_ik(arm, path, tr.mode_gamma(arm, path, mode)).q
        span[mode] = np.ptp(np.asarray(q), axis=0)
    # the boom moves least in both; the favoured joint moves more in its own mode
    assert span["bucket"][2] > span["stick"][2]
    assert span["stick"][1] > span["bucket"][1]
    assert span["bucket"][0] < span["bucket"][2]


def test_contour_error_and_path_frame(arm):
    """The contour error is the normal component of the tip error (0 along the path, the
    whole error across it, the distance where the plan stands still); the path frame's
    normals are unit and normal to the planned tip velocity, and the in-cut mask marks the
    planned cut."""
    import jax.numpy as jnp
    import numpy as np

    from exjax import kinematics as kin
    from exjax.params import default_soil

    n = jnp.array([0.6, 0.8])
    assert float(kin.contour_error(jnp.array([0.8, -0.6]) * 0.05, n)) < 1e-15  # along the path
    assert np.isclose(float(kin.contour_error(0.05 * n, n)), 0.05)  # across it
    assert np.isclose(float(kin.contour_error(jnp.array([0.03, 0.04]), jnp.zeros(2))), 0.05)  # still plan
    vel = np.array([[1.0, 0.0], [0.0, -0.5], [1e-4, 0.0]])
    tips = np.array([[5.0, -1.0], [5.0, -2.0], [5.0, -1.7]])  # ground at -1.8 m: above, 20 cm deep, above
    soil = default_soil()
    normal, cut = tr.path_frame(tips, vel, soil)
    np.testing.assert_allclose(np.linalg.norm(normal[:2], axis=1), 1.0)
    np.testing.assert_allclose(np.sum(normal[:2] * vel[:2], axis=1), 0.0, atol=1e-15)
    assert np.all(normal[2] == 0)  # slower than 1 cm/s: no direction
    assert list(cut) == [False, True, False]
