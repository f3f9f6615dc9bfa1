"""Omega_eta's parts (exjax.disturbance, exjax.eta_period): each bound never exceeded inside its
premises and attained, or nearly, at a constructed worst case."""
import dataclasses

import numpy as np

from exjax import simulate as sim
from exjax.config import two_rate_config


def test_soil_bound_attained_by_a_reversal_and_never_exceeded(arm):
    """The structured method's soil part at one pose: the plant's force at k_c's maximum and the
    controller's at nominal k_c, at the same depth, with the estimated tip velocity
    opposite the true one and the force along the row's worst direction, reach the bound
    (to the force fade at 10 m/s); random velocity pairs, k_c and payloads stay below it."""
    import jax
    import jax.numpy as jnp

    from exjax import disturbance as dist
    from exjax import dynamics as dyn
    from exjax import kinematics as kin
    from exjax import soil as soil_mod
    from exjax.params import default_soil, replace

    soil = replace(default_soil(), ground_z=jnp.asarray(-1.8))
    q = jnp.array([0.35, -1.6, -1.4])  # a digging pose
    tip = kin.tip_position(arm, q)
    soil = replace(soil, ground_z=tip[1] + 0.3)  # teeth 0.3 m deep
    h = float(soil_mod.cut_depth(soil, tip))
    kc_hi, kc_nom = 245000.0, 181300.0
    for joint in range(3):
        bound = float(dist.soil_row_bound(arm, soil, q, jnp.zeros(1), kc_hi, kc_nom, h)[joint])
        jt = kin.tip_jacobian(arm, q).T
        row = jnp.linalg.solve(dyn.mass_matrix(arm, q, 0.0), jt)[joint]
        # the force direction is the velocity's opposite turned by atan(psi): pick the
        # velocity whose force points along the row
        ang = jnp.arctan2(row[1], row[0]) + jnp.pi - jnp.arctan(soil.psi)
        v = 10.0 * jnp.array([jnp.cos(ang), jnp.sin(ang)])
        f_true = soil_mod.soil_force(soil, tip, v, kc_hi)
        f_hat = soil_mod.soil_force(soil, tip, -v, kc_nom)
        acc = jnp.linalg.solve(dyn.mass_matrix(arm, q, 0.0), -jt @ f_true + jt @ f_hat)  # D^-1 (tau_L - tau_L^)
        assert abs(float(acc[joint])) <= bound * (1 + 1e-12)
        assert abs(float(acc[joint])) >= 0.999 * bound, (joint, float(acc[joint]), bound)
    keys = jax.random.split(jax.random.key(3), 4)
    v1, v2 = (jax.random.normal(k, (500, 2)) * 2 for k in keys[:2])
    kc = jax.random.uniform(keys[2], (500,), minval=117600.0, maxval=kc_hi)
    pay = jax.random.uniform(keys[3], (500,), minval=0.0, maxval=3000.0)
    grid = jnp.linspace(0.0, 3000.0, 5)
    bound = dist.soil_row_bound(arm, soil, q, grid, kc_hi, kc_nom, h)

    def realised(a, b, k, m):
        jt = kin.tip_jacobian(arm, q).T
        d = soil_mod.soil_force(soil, tip, a, k) - soil_mod.soil_force(soil, tip, b, kc_nom)
        return jnp.abs(jnp.linalg.solve(dyn.mass_matrix(arm, q, m), -jt @ d))

    r = jax.vmap(realised)(v1, v2, kc, pay)
    assert bool(jnp.all(r <= bound * (1 + 1e-9)))


def test_payload_bound_follows_its_premise_per_period_and_is_nearly_attained(arm):
    """The structured payload part with a premise per period (A54): per period k, the
    effect |dm| (|D(m)^-1 P| a_max + |D(m)^-1 n_1|), D at the true payload m, over every
    true payload in [0, the cap] and every |dm| <= pe_k (a fine grid at that period's pose;
    the effect is linear in |dm| at a given m) never exceeds the bound and reaches it to
    within its 10 % and the mass grid's. That includes an estimate heavier than the plan over
    a light true payload, which the construction before session 13 missed. A light period's
    bound is below the one a constant premise at the heaviest period's value gives. The
    premise is rho_max b V Ts (h_0 + ... + h_k), capped by payload_error."""
    import types

    import jax
    import jax.numpy as jnp

    from exjax import disturbance as dist
    from exjax import dynamics as dyn

    base = dict(dataclasses.asdict(two_rate_config()), n_sub=1, eta_window=0, payload_error_affine=())  # pe_k alone
    cfg = types.SimpleNamespace(**base, n_steps=3)
    pe = dist.payload_error_bound(np.array([0.3, 0.5, 0.5]), 1.2, cfg)
    rho = cfg.rho_range[1]
    np.testing.assert_allclose(pe, np.minimum(cfg.payload_error, rho * 1.2 * cfg.payload_speed_bound * cfg.ts
                                              * np.array([0.3, 0.8, 1.3])))
    pe = np.array([250.0, 700.0, 1500.0])  # the bound's own argument: any per-period premise
    q = np.array([[0.35, -1.6, -1.4], [0.3, -1.5, -1.2], [0.25, -1.4, -0.9]])
    qd = np.array([[0.2, -0.4, 0.9], [0.1, -0.3, 1.2], [0.0, -0.2, 1.5]])
    m = np.array([100.0, 300.0, 600.0])  # the plan's payload
    bound = np.asarray(dist.payload_mismatch_bound(arm, q, qd, m, pe, cfg, True))
    a_max = np.asarray(cfg.accel_bound)
    cap = float(dist.payload_grid(m, cfg)[-1])

    def value(qi, qdi, m_true, dm):
        p = dyn.mass_matrix(arm, qi, 1.0) - dyn.mass_matrix(arm, qi, 0.0)
        b = dyn.bias_forces(arm, qi, qdi, 1.0) - dyn.bias_forces(arm, qi, qdi, 0.0)
        d_inv = jnp.linalg.inv(dyn.mass_matrix(arm, qi, m_true))
        return jnp.abs(dm) * (jnp.abs(d_inv @ p) @ a_max + jnp.abs(d_inv @ b))

    f = jax.jit(jax.vmap(jax.vmap(value, (None, None, None, 0)), (None, None, 0, None)))
    for k in range(3):
        brute = np.asarray(f(q[k], qd[k], np.linspace(0.0, cap, 801), np.linspace(-pe[k], pe[k], 41)))
        brute = brute.max(axis=(0, 1))
        assert np.all(brute <= bound[k] * (1 + 1e-12)), (k, brute, bound[k])
        assert np.all(bound[k] <= 1.1 * brute * 1.01), (k, brute, bound[k])
        # the case the old grid missed: the estimate 300 kg above the plan, the bucket empty
        missed = np.asarray(value(q[k], qd[k], 0.0, min(m[k] + 300.0, pe[k])))
        assert np.all(missed <= bound[k])
    const = np.asarray(dist.payload_mismatch_bound(arm, q, qd, m, np.full(3, pe.max()), cfg, True))
    np.testing.assert_allclose(const[2], bound[2], rtol=1e-12)  # the same premise at the heaviest period
    assert np.all(bound[0] < 0.7 * const[0])


def test_payload_bound_under_the_affine_premise_is_sound_and_smaller(arm):
    """The payload part with |dm| <= min(pe_k, c m + d), m the true payload (A68): brute force
    over true payloads and every |dm| the premise allows at each of them never exceeds the
    bound; the bound is reached to within its 10 %, the mass grid and the cell's slope
    (each cell of the grid takes the premise at its heavier end); it is below the bound of
    pe_k alone where c m + d < pe_k, and equal to it where the affine premise never binds."""
    import types

    import jax
    import jax.numpy as jnp

    from exjax import disturbance as dist
    from exjax import dynamics as dyn

    q = np.array([[0.35, -1.6, -1.4], [0.3, -1.5, -1.2], [0.25, -1.4, -0.9]])
    qd = np.array([[0.2, -0.4, 0.9], [0.1, -0.3, 1.2], [0.0, -0.2, 1.5]])
    m, pe = np.array([100.0, 300.0, 600.0]), np.array([250.0, 700.0, 1500.0])
    base = dict(dataclasses.asdict(two_rate_config()), n_sub=1, eta_window=0, payload_error_affine=(0.4, 60.0))
    cfg = types.SimpleNamespace(**base, n_steps=3)
    bound = np.asarray(dist.payload_mismatch_bound(arm, q, qd, m, pe, cfg, True))
    a_max, cap = np.asarray(cfg.accel_bound), float(dist.payload_grid(m, cfg)[-1])

    def value(qi, qdi, m_true, frac, pe_k):  # |dm| = frac x its premise at m_true
        p = dyn.mass_matrix(arm, qi, 1.0) - dyn.mass_matrix(arm, qi, 0.0)
        b = dyn.bias_forces(arm, qi, qdi, 1.0) - dyn.bias_forces(arm, qi, qdi, 0.0)
        d_inv = jnp.linalg.inv(dyn.mass_matrix(arm, qi, m_true))
        dm = frac * jnp.minimum(pe_k, 0.4 * m_true + 60.0)
        return dm * (jnp.abs(d_inv @ p) @ a_max + jnp.abs(d_inv @ b))

    f = jax.jit(jax.vmap(jax.vmap(value, (None, None, None, 0, None)), (None, None, 0, None, None)))
    plain = types.SimpleNamespace(**base, n_steps=3)
    plain.payload_error_affine = ()
    alone = np.asarray(dist.payload_mismatch_bound(arm, q, qd, m, pe, plain, True))
    for k in range(3):
        brute = np.asarray(f(q[k], qd[k], np.linspace(0.0, cap, 1601), np.linspace(0.0, 1.0, 11),
                             pe[k])).max(axis=(0, 1))
        assert np.all(brute <= bound[k] * (1 + 1e-12)), (k, brute, bound[k])
        assert np.all(bound[k] <= 1.1 * 2.0 * brute), (k, brute, bound[k])
        assert np.all(bound[k] < 0.9 * alone[k]), (k, bound[k], alone[k])
    cfg.payload_error_affine = (1.0, 2000.0)  # c m + d > pe_k everywhere: pe_k alone
    np.testing.assert_allclose(dist.payload_mismatch_bound(arm, q, qd, m, pe, cfg, True), alone, rtol=1e-14)


def test_state_bound_attained_at_a_corner_and_never_exceeded_inside(arm):
    """The structured method's rigid-body part at one pose (A53): the largest |row_j| of
    D(m)^-1 ((D(q) - D(th)) a + CG(q, qd) - CG(th, thd)) over the corners of the stated boxes
    and the payload grid, times 1.2. A corner at a grid payload attains bound / 1.2; random
    points inside the boxes, at random payloads up to the cap, stay below the bound; and it
    is tighter than the earlier |D^-1| times the torque's componentwise maximum."""
    import jax
    import jax.numpy as jnp

    from exjax import disturbance as dist
    from exjax import dynamics as dyn

    import types

    # one pose, no window: the bound's per-pose value (a stand-in for Config: n_steps is derived)
    cfg = types.SimpleNamespace(**{**dataclasses.asdict(two_rate_config()), "n_sub": 1, "eta_window": 0}, n_steps=1)
    q, qd, m = np.array([0.35, -1.6, -1.4]), np.array([0.2, -0.4, 0.9]), 1200.0
    bound = np.asarray(dist.state_mismatch_bound(arm, q[None], qd[None], np.array([m]), cfg))[0]
    e0, e1 = np.deg2rad(cfg.observer_angle_bound_deg), np.deg2rad(cfg.observer_rate_bound_deg)
    a_max, grid = np.asarray(cfg.accel_bound), np.asarray(dist.payload_grid(np.array([m]), cfg))

    def value(s0, s1, sa, mm):
        a = sa * a_max
        qh, qdh = q + s0 * e0, qd + s1 * e1
        tau = (dyn.mass_matrix(arm, q, m) @ a - dyn.mass_matrix(arm, qh, m) @ a
               + dyn.coriolis_gravity(arm, q, qd, m) - dyn.coriolis_gravity(arm, qh, qdh, m))
        return jnp.abs(jnp.linalg.solve(dyn.mass_matrix(arm, q, mm), tau)), tau

    f = jax.jit(jax.vmap(value))
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3, indexing="ij")).reshape(3, -1).T
    i0, i1, ia = (x.ravel() for x in np.meshgrid(np.arange(8), np.arange(8), np.arange(8), indexing="ij"))
    s0, s1, sa = signs[i0], signs[i1], signs[ia]  # the 512 corners
    corners = [f(s0, s1, sa, np.full(512, mm))[0] for mm in grid]
    np.testing.assert_allclose(np.max(np.stack(corners), axis=(0, 1)), bound / 1.2, rtol=1e-9)
    rng = np.random.default_rng(0)
    u = [rng.uniform(-1, 1, (4000, 3)) for _ in range(3)]
    inside, tau = f(*u, rng.uniform(0, grid[-1], 4000))
    assert np.all(np.asarray(inside) <= bound), (np.asarray(inside).max(0), bound)
    # and adversarially: projected gradient ascent inside the boxes from 16 starts per joint
    for j in range(3):
        def score(x, j=j):
            return value(jnp.tanh(x[:3]), jnp.tanh(x[3:6]), jnp.tanh(x[6:9]), grid[-1] * jax.nn.sigmoid(x[9]))[0][j]

        step = jax.jit(jax.vmap(lambda x: x + 0.3 * jnp.sign(jax.grad(score)(x))))
        x = jnp.asarray(rng.normal(size=(16, 10)))
        for _ in range(60):
            x = step(x)
        found = float(jnp.max(jax.vmap(score)(x)))
        assert found <= bound[j], (j, found, bound[j])
    old = np.max(np.stack([np.abs(np.linalg.inv(dyn.mass_matrix(arm, q, mm))) for mm in grid]), axis=0) @ np.max(
        np.abs(np.asarray(f(s0, s1, sa, np.full(512, m))[1])), axis=0)
    assert np.all(bound / 1.2 <= old * (1 + 1e-12)) and np.any(bound / 1.2 < 0.9 * old)


def test_period_omega_eta_from_the_commanded_accel(arm):
    """A60 (exjax.eta_period): the affine bound M(alpha) of the payload and rigid-body parts
    (1) at one pose, over random accelerations inside the box alpha, payloads up to the cap
    and observer errors inside their box, never below the realised value and attained at a
    corner within a few per cent; (2) along the default plan, at alpha = accel_bound never
    below the a-priori M (a max of sums is at most a sum of maxes), so the loop's
    min(M, M(alpha)) is M at the stated box; (3) B_d of the period's interval by the sums of
    ``input_response_sums`` equals ``sets.segment_integral_supports``."""
    import types

    import jax
    import jax.numpy as jnp

    from exjax import control as ctl
    from exjax import disturbance as dist
    from exjax import dynamics as dyn
    from exjax import eta_period as ep
    from exjax import sets

    q, qd, m = np.array([0.35, -1.6, -1.4]), np.array([0.2, -0.4, 0.9]), 600.0
    cfg = types.SimpleNamespace(**{**dataclasses.asdict(two_rate_config()), "n_sub": 1, "eta_window": 0}, n_steps=1)
    grid = dist.payload_grid(np.array([m]), cfg)
    e0, e1 = np.deg2rad(cfg.observer_angle_bound_deg), np.deg2rad(cfg.observer_rate_bound_deg)
    # the max over payloads
    g_p, n_p = (np.asarray(x).max(axis=0)[0] for x in ep._payload_mats(arm, q[None], qd[None], grid))
    g_s, n_s = (np.asarray(x)[0] for x in ep._state_mats(arm, q[None], qd[None], jnp.array([m]), grid, e0, e1))
    alpha = np.array([12.0, 20.0, 90.0])
    rng = np.random.default_rng(3)

    def payload_part(a, mm):  # per kg of payload error: D(m)^-1 (P a + n_1)
        p = dyn.mass_matrix(arm, q, 1.0) - dyn.mass_matrix(arm, q, 0.0)
        b = dyn.bias_forces(arm, q, qd, 1.0) - dyn.bias_forces(arm, q, qd, 0.0)
        return jnp.abs(jnp.linalg.solve(dyn.mass_matrix(arm, q, mm), p @ a + b))

    def state_part(a, s0, s1, mm):
        qh, qdh = q + s0 * e0, qd + s1 * e1
        tau = (dyn.mass_matrix(arm, q, m) - dyn.mass_matrix(arm, qh, m)) @ a + dyn.coriolis_gravity(
            arm, q, qd, m) - dyn.coriolis_gravity(arm, qh, qdh, m)
        return jnp.abs(jnp.linalg.solve(dyn.mass_matrix(arm, q, mm), tau))

    a = rng.uniform(-1, 1, (4000, 3)) * alpha
    mm = rng.uniform(0.0, float(grid[-1]), 4000)
    s0, s1 = rng.uniform(-1, 1, (4000, 3)), rng.uniform(-1, 1, (4000, 3))
    pay = np.asarray(jax.jit(jax.vmap(payload_part))(a, mm))
    st = np.asarray(jax.jit(jax.vmap(state_part))(a, s0, s1, mm))
    assert np.all(pay <= g_p @ alpha + n_p + 1e-9) and np.all(st <= g_s @ alpha + n_s + 1e-9)
    # attained, nearly: for each joint's row i, the corner a = alpha sign(row_i(D^-1 P)) sign((D^-1 n_1)_i)
    p1 = np.asarray(dyn.mass_matrix(arm, q, 1.0) - dyn.mass_matrix(arm, q, 0.0))
    n1 = np.asarray(dyn.bias_forces(arm, q, qd, 1.0) - dyn.bias_forces(arm, q, qd, 0.0))
    for i in range(3):
        def corner(mm):
            d_inv = np.linalg.inv(np.asarray(dyn.mass_matrix(arm, q, mm)))
            return float(payload_part(alpha * np.sign((d_inv @ p1)[i]) * np.sign((d_inv @ n1)[i]), mm)[i])
        best = max(corner(g) for g in np.linspace(0.0, float(grid[-1]), 9))
        assert best >= 0.97 * (g_p @ alpha + n_p)[i], (i, best, (g_p @ alpha + n_p)[i])
    # (2) along the default plan
    model = sim.build_model(two_rate_config())
    b = model.bounds
    stated = np.asarray(b.post_const) + np.einsum("kij,j->ki", np.asarray(b.post_gain), np.asarray(b.accel_bound))
    assert np.all(stated >= np.asarray(b.mismatch_bound) * (1 - 1e-12))
    # (3) the period's B_d [lo, hi] by the sums, against the quadrature
    g = model.ctrl.gains
    b_s = ctl.design_model(g.kp, g.kv, 0.1, True)[2]
    tmpl = sets.Template(model.est.normals, model.est.vertex_maps)
    sums = ep.input_response_sums(tmpl, b_s, 0.1)
    m_a, pad = np.array([40.0, 100.0, 900.0]), np.array([5.0, 5.0, 5.0])  # eta_hi = M + the observer part
    fake = types.SimpleNamespace(mismatch_bound=m_a[None], post_const=np.array([[10.0, 200.0, 0.0]]),
                                 post_gain=np.zeros((1, 3, 3)), eta_lo=-(m_a + pad)[None], eta_hi=(m_a + pad)[None])
    w_prior = np.full((3, tmpl.normals.shape[0]), 7.0)
    got = ep.period_bound(fake, w_prior, 0, np.zeros(3), sums)
    np.testing.assert_allclose(np.asarray(got.hi), [15.0, 105.0, 5.0])  # the stick's M(alpha) is not tighter
    np.testing.assert_allclose(np.asarray(got.lo), -np.asarray(got.hi))
    np.testing.assert_array_equal(np.asarray(got.w_support)[1], w_prior[1])
    for j in (0, 2):
        ref = sets.segment_integral_supports(tmpl, b_s[j], 0.1, float(got.lo[j]), float(got.hi[j]))
        np.testing.assert_allclose(np.asarray(got.w_support)[j], np.asarray(ref), rtol=1e-12)
