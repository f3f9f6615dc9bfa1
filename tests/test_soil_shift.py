"""A71: the controller's own soil estimate as a known shift of the period's Omega_eta
(``loop.soil_accel``, ``eta_period.shifted_bound``). The identity the bound rests on, and the
shift's B_d against the design model's exact response (both fail with the shift's sign reversed)."""
import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from exjax import control as ctl
from exjax import dynamics as dyn
from exjax import eta_period as ep
from exjax import loop
from exjax import sets
from exjax import soil as soil_mod
from exjax.config import two_rate_config


def test_the_mismatch_less_the_shift_has_no_part_of_the_estimates_force(model, spec):
    """With the computed torque tau = D_h a + N_h + tl^ on the plant D qdd = tau - tl - N, exactly
    a + s - qdd = D^-1 (D - D_h)(a + s) - D^-1 (N_h - N) + D^-1 tl, s = D_h^-1 tl^ (``soil_accel``):
    the estimate's force is gone from it. At dig poses, with the true state, payload and soil
    force away from the estimate's; and with them equal and no true force, a - qdd = -s."""
    spec = dataclasses.replace(spec, soil_shift=True)
    arm, rng = model.arm_nom, np.random.default_rng(7)
    n_grid = model.ref.q.shape[0]
    idx = rng.integers(n_grid // 5, 4 * n_grid // 5, 64)  # 2-8 s: in the cut
    q = np.asarray(model.ref.q)[idx] + rng.uniform(-1, 1, (64, 3)) * np.deg2rad(1.5)
    qd = np.asarray(model.ref.qd)[idx] + rng.uniform(-1, 1, (64, 3)) * 0.5
    th, thd = q + rng.uniform(-1, 1, (64, 3)) * 0.02, qd + rng.uniform(-1, 1, (64, 3)) * 0.5
    a = rng.uniform(-1, 1, (64, 3)) * np.array([30.0, 50.0, 200.0])
    m_hat, m = rng.uniform(0, 1500, 64), rng.uniform(0, 1500, 64)
    kc = rng.uniform(1.2e5, 2.4e5, 64)

    def one(i, q, qd, th, thd, a, m_hat, m, kc):
        s = loop.soil_accel(model, spec, i, th, thd, m_hat)
        tau = loop._ctc(model, spec, i, th, thd, a, m_hat)
        tl = soil_mod.load_torque(arm, model.soil, q, qd, kc)
        lhs = a + s - dyn.forward_dynamics(arm, q, qd, tau, tl, m)
        d, d_h = dyn.mass_matrix(arm, q, m), dyn.mass_matrix(arm, th, m_hat)
        rhs = jnp.linalg.solve(d, (d - d_h) @ (a + s) - dyn.bias_forces(arm, th, thd, m_hat)
                               + dyn.bias_forces(arm, q, qd, m) + tl)
        same = a - dyn.forward_dynamics(arm, th, thd, tau, jnp.zeros(3), m_hat)  # the plant at the estimate
        return s, lhs, rhs, same

    s, lhs, rhs, same = (np.asarray(x) for x in jax.jit(jax.vmap(one))(idx, q, qd, th, thd, a, m_hat, m, kc))
    assert np.percentile(np.abs(s[:, 2]), 50) > 10.0  # the poses are in the soil: the shift is not trivial
    np.testing.assert_allclose(lhs, rhs, rtol=1e-9, atol=1e-9 * np.abs(a).max())
    np.testing.assert_allclose(same, -s, rtol=1e-9, atol=1e-9)


def test_the_shift_is_the_design_models_exact_response_and_is_taken_where_tighter():
    """``shifted_bound`` on a period whose estimate sits 0.3 m deep: where the estimate's soil part
    is what the alternative drops (stick, bucket), the shift is taken and the interval narrows by
    that part; B_d of it holds the design model's exact response to -s held over each substep
    (scipy's expm) to round-off, for the default's gains and for stiffer ones on a coarser grid,
    where the midpoint rule would miss it by more than 1e-3 of it; where there is none
    (the boom), the period's bound is ``period_bound``'s."""
    cfg = two_rate_config()
    kp, kv, ts, n = np.array(cfg.kp), np.array(cfg.kv), cfg.ts, cfg.n_sub
    dt = ts / n
    tmpl = sets.make_template(cfg.n_dirs, ts)
    normals = np.asarray(tmpl.normals)
    sums = ep.input_response_sums(tmpl, ctl.design_model(kp, kv, ts, True)[2], ts)
    held = np.asarray(ctl.held_responses(kp, kv, ts, n))
    m_a, pad = np.array([40.0, 300.0, 1300.0]), np.array([80.0, 90.0, 450.0])
    soil = np.array([[[0.0, 100.0, 900.0], [0.0, 80.0, 700.0]]])  # per metre, true and estimated depth
    fake = types.SimpleNamespace(mismatch_bound=m_a[None], post_const=(m_a - 1.0)[None], post_gain=np.zeros((1, 3, 3)),
                                 eta_lo=-(m_a + pad)[None], eta_hi=(m_a + pad)[None], depth_bound=np.array([0.5]),
                                 post_soil=soil, post_payload=ep.no_payload_cells(1))
    w_prior = np.full((3, normals.shape[0]), 1e3)
    rng = np.random.default_rng(2)
    s_sub = rng.uniform(-1, 1, (n, 3)) * np.array([1.0, 20.0, 150.0]) + np.array([0.0, 5.0, 60.0])
    accel = rng.uniform(-1, 1, (n, 3)) * 10.0
    depths, pay = jnp.array([0.4, 0.3]), (0.0, 0.0)
    got = ep.shifted_bound(fake, w_prior, 0, s_sub, accel, sums, held, normals, depths, pay)
    base = ep.period_bound(fake, w_prior, 0, np.abs(accel).max(0), sums, depths, pay)
    alt = ep.period_bound(fake, w_prior, 0, np.abs(accel + s_sub).max(0), sums, depths.at[1].set(0.0), pay)
    np.testing.assert_array_equal(np.asarray(got.shifted), [False, True, True])
    np.testing.assert_allclose(np.asarray(base.mismatch - got.mismatch), [0.0, 24.0, 210.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(got.hi)[1:], np.asarray(alt.hi)[1:], rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(got.w_support)[0], np.asarray(base.w_support)[0])
    for j in (1, 2):
        a_c = np.array([[0.0, 1.0], [-kp[j], -kv[j]]])
        big = np.zeros((3, 3))
        big[:2, :2], big[1, 2] = a_c * dt, dt
        held = scipy.linalg.expm(big)[:2, 2]  # int_0^dt expm(A u) B du
        exact = sum(scipy.linalg.expm(a_c * (ts - (i + 1) * dt)) @ held * (-s_sub[i, j]) for i in range(n))
        added = np.asarray(got.w_support)[j] - np.asarray(alt.w_support)[j]
        assert np.all(added >= normals @ exact)  # sound: B_d of the shift holds the exact response
        assert np.all(added - normals @ exact <= 2e-9 * np.abs(s_sub[:, j]).max() * np.asarray(sums)[j, 2] + 1e-12)
        # the shift with its sign reversed would not hold it
        assert np.any(normals @ (-exact) + 1e-3 * np.abs(s_sub[:, j]).max() * np.asarray(sums)[j, 2] < normals @ exact)
    # stiffer gains on a coarser grid: the exact response where the midpoint rule errs by over 1e-3
    kp2, kv2, n2 = np.full(3, 3600.0), np.full(3, 120.0), 10
    h2 = np.asarray(ctl.held_responses(kp2, kv2, ts, n2))
    mid = np.asarray(ctl.design_model(kp2, kv2, ts, True, n_quad=n2)[2]) * (ts / n2)
    a_c = np.array([[0.0, 1.0], [-kp2[0], -kv2[0]]])
    big = np.zeros((3, 3))
    big[:2, :2], big[1, 2] = a_c * ts / n2, ts / n2
    ref = np.stack([scipy.linalg.expm(a_c * (ts - (i + 1) * ts / n2)) @ scipy.linalg.expm(big)[:2, 2]
                    for i in range(n2)])
    np.testing.assert_allclose(h2[0], ref, rtol=1e-9, atol=1e-15)
    assert np.abs(mid[0] - ref).sum() > 1e-3 * np.abs(ref).sum()
