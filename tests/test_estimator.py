"""The estimator's e_dot interval from a period's 1 ms angle samples (A61,
``estimator.rate_interval``): never exceeded, attained by the constructed worst case."""
import jax
import jax.numpy as jnp
import numpy as np

from exjax import estimator as est


def _period(rng, n, dt, m_bound, noise, r_v=None, r_e=None, n_sub=None, end_state=False):
    """A plan, commanded accelerations and the exact error recursion with chosen residuals:
    e_{j+1} = e_j + dt ed_j + (plan's one-substep remainder) - dt^2/2 a_j + r_e,j,
    ed_{j+1} = ed_j + (qd_d,j+1 - qd_d,j) - dt a_j + r_v,j."""
    t = np.arange(n + 1)[:, None] * dt
    w = rng.uniform(1, 6, 3)
    q_plan = 0.3 * np.sin(w * t + rng.uniform(0, 6, 3))
    qd_plan = 0.3 * w * np.cos(w * t + rng.uniform(0, 6, 3))  # any grid values: the recursion is exact
    accel = rng.uniform(-50, 50, (n, 3))
    r_v = rng.uniform(-1, 1, (n, 3)) * m_bound * dt if r_v is None else r_v
    r_e = rng.uniform(-1, 1, (n, 3)) * m_bound * dt**2 / 2 if r_e is None else r_e
    e, ed = np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
    e[0], ed[0] = rng.uniform(-0.01, 0.01, 3), rng.uniform(-0.2, 0.2, 3)
    for j in range(n):
        e[j + 1] = (e[j] + dt * ed[j] + (q_plan[j + 1] - q_plan[j] - dt * qd_plan[j]) - dt**2 / 2 * accel[j]
                    + r_e[j])
        ed[j + 1] = ed[j] + (qd_plan[j + 1] - qd_plan[j]) - dt * accel[j] + r_v[j]
    n_sub = rng.uniform(-1, 1, (n, 3)) * noise if n_sub is None else n_sub
    out = (e[:-1] - n_sub, accel, q_plan, qd_plan, ed[-1])
    return out + (e[-1],) if end_state else out


def test_rate_interval_holds_the_true_rate_and_is_attained():
    n, dt = 100, 1e-3
    noise = np.full(3, np.deg2rad(0.5))
    m_bound = np.array([30.0, 200.0, 1200.0])
    f = jax.jit(lambda *a: est.rate_interval(*a, dt, jnp.asarray(noise), jnp.asarray(m_bound)))
    rng = np.random.default_rng(0)
    slack = []
    for _ in range(300):  # random residuals and noise inside their bounds
        e_meas, accel, q_plan, qd_plan, ed_true = _period(rng, n, dt, m_bound, noise)
        lo, hi = (np.asarray(x) for x in f(e_meas, accel, q_plan, qd_plan))
        assert np.all(lo <= ed_true) and np.all(ed_true <= hi)
        slack.append(np.minimum(ed_true - lo, hi - ed_true) / (hi - lo))
    assert np.min(slack) > 0
    # the constructed worst case: every residual pushing e_dot up against the samples
    # (r_v = +M dt, r_e = -M dt^2 / 2) and the noise at +N on the last sample, -N on the
    # others: the true e_dot sits on every window's upper edge, so on the interval's
    r_v = np.broadcast_to(m_bound * dt, (n, 3))
    r_e = np.broadcast_to(-m_bound * dt**2 / 2, (n, 3))
    n_sub = np.broadcast_to(-noise, (n, 3)).copy()
    n_sub[-1] = noise
    e_meas, accel, q_plan, qd_plan, ed_true = _period(rng, n, dt, m_bound, noise, r_v, r_e, n_sub)
    lo, hi = (np.asarray(x) for x in f(e_meas, accel, q_plan, qd_plan))
    assert np.all(lo < ed_true)
    np.testing.assert_allclose(hi, ed_true, rtol=0, atol=1e-8)
    assert np.all(hi >= ed_true)
    # no wider than the best single window, 2 N / (L dt) + M dt (L + 4) / 2 (about 2 sqrt(N M)),
    # and well inside the M Ts that the period's mismatch alone can move e_dot by
    lags = np.asarray(est.RATE_WINDOWS, float)[:, None]
    best = np.min(2 * noise / (lags * dt) + m_bound * dt * (lags + 4) / 2, axis=0)
    half = 0.5 * (hi - lo)
    assert np.all(half <= best * (1 + 1e-9)) and np.all(half < 0.4 * m_bound * 0.1)


def test_sample_slabs_hold_the_true_state_and_are_attained():
    """Each slab lo <= e_n - L dt ed_n <= hi of ``estimator.sample_slabs`` (A62) holds the true
    end state for random residuals and noise inside their bounds; the constructed worst case
    (every residual pushing e_dot up, the noise at -N) puts it on every slab's lower edge."""
    n, dt = 100, 1e-3
    noise = np.full(3, np.deg2rad(0.5))
    m_bound = np.array([30.0, 200.0, 1200.0])
    f = jax.jit(lambda *a: est.sample_slabs(*a, dt, jnp.asarray(noise), jnp.asarray(m_bound))[1:])
    rng = np.random.default_rng(1)
    lags = np.asarray([w for w in est.SAMPLE_LAGS if w <= n])
    for _ in range(200):
        e_meas, accel, q_plan, qd_plan, ed_true, e_true = _period(rng, n, dt, m_bound, noise, end_state=True)
        lo, hi = (np.asarray(x) for x in f(e_meas, accel, q_plan, qd_plan))
        val = e_true[None] - lags[:, None] * dt * ed_true[None]
        assert np.all(lo <= val) and np.all(val <= hi)
    r_v = np.broadcast_to(m_bound * dt, (n, 3))
    r_e = np.broadcast_to(-m_bound * dt**2 / 2, (n, 3))
    e_meas, accel, q_plan, qd_plan, ed_true, e_true = _period(rng, n, dt, m_bound, noise, r_v, r_e,
                                                              np.broadcast_to(-noise, (n, 3)), end_state=True)
    lo, hi = (np.asarray(x) for x in f(e_meas, accel, q_plan, qd_plan))
    val = e_true[None] - lags[:, None] * dt * ed_true[None]
    np.testing.assert_allclose(lo, val, rtol=0, atol=1e-10)
    assert np.all(hi > val)


def test_sample_depth_bound_holds_the_true_depth_and_is_attained():
    """A63 (``loop.sample_depths``): around dig poses of the plan, with the angle noise, the
    observer's rate error and |a - qdd| inside their bounds, the true depth at any instant of
    the substep never exceeds the bound; the noise box's corner that lowers the teeth most
    comes within the second-order term of it."""
    from exjax import kinematics as kin
    from exjax import simulate as sim
    from exjax import soil as soil_mod
    from exjax.config import two_rate_config
    from exjax.loop import sample_depths

    model = sim.build_model(two_rate_config())
    dt = 1e-3
    n_b, e1 = np.asarray(model.ctrl.noise), np.asarray(model.bounds.premise_scale[1])
    rng = np.random.default_rng(4)
    idx = rng.integers(2000, 9000, 40)  # substeps in the cut
    q_meas = np.asarray(model.ref.q)[idx] + rng.uniform(-1, 1, (40, 3)) * np.deg2rad(1.0)
    thd = np.asarray(model.ref.qd)[idx] + rng.uniform(-1, 1, (40, 3)) * 0.3
    acc = rng.uniform(-1, 1, (40, 3)) * np.array([20.0, 30.0, 150.0])
    m_b = np.asarray(model.bounds.mismatch_bound)[idx // 100]
    heights = jax.vmap(lambda *a: sample_depths(model, *a, dt))(q_meas, q_meas, thd, acc, m_b)
    bound = np.asarray(soil_mod.depth_below(model.soil, heights[:, 0]))
    depth = jax.jit(jax.vmap(lambda q: soil_mod.cut_depth(model.soil, kin.tip_position(model.arm_nom, q))))
    worst = np.zeros(40)
    for _ in range(200):  # random realisations inside the premises, over the substep
        q0 = q_meas - rng.uniform(-1, 1, (40, 3)) * n_b
        qd = thd - rng.uniform(-1, 1, (40, 3)) * e1
        qdd = acc - rng.uniform(-1, 1, (40, 3)) * m_b
        for t in (0.0, 0.5 * dt, dt):
            worst = np.maximum(worst, np.asarray(depth(q0 + qd * t + 0.5 * qdd * t**2)))
    assert np.all(worst <= bound)
    # the corner: every joint at its noise bound in the direction that lowers the teeth
    jz = np.asarray(jax.vmap(lambda q: kin.tip_jacobian(model.arm_nom, q))(q_meas))[:, 1]
    delta = n_b + dt * (np.abs(thd) + e1) + 0.5 * dt**2 * (np.abs(acc) + m_b)
    corner = np.asarray(depth(q_meas - np.sign(jz) * delta))
    assert np.all(corner <= bound)
    base = np.asarray(depth(q_meas))
    in_soil = base > 0.05
    assert in_soil.sum() >= 20
    rise_bound, rise_corner = (bound - base)[in_soil], (corner - base)[in_soil]
    assert np.all(rise_corner > 0.9 * rise_bound), np.min(rise_corner / rise_bound)
