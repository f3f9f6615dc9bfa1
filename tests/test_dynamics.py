"""Plant invariants (MODEL.md "Plant") against closed forms and independent references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import exjax
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import plant
from exjax.params import default_soil, replace


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform([-0.5, -2.5, -2.5], [1.0, -0.3, 0.5], size=(n, 3))
    qd = rng.normal(size=(n, 3))
    return jnp.asarray(q), jnp.asarray(qd)


def test_public_api_names(arm):
    q = jnp.array([0.3, -1.2, -1.0])
    assert exjax.tip_position(arm, q).shape == (2,)
    assert exjax.tip_jacobian(arm, q).shape == (2, 3)
    assert exjax.mass_matrix(arm, q).shape == (3, 3)
    for f in (exjax.coriolis,):
        assert f(arm, q, q).shape == (3,)
    assert exjax.gravity(arm, q).shape == (3,)
    assert exjax.friction(arm, q).shape == (3,)
    assert exjax.forward_dynamics(arm, q, q, q, q).shape == (3,)


def test_tip_matches_convention(arm):
    q = jnp.array([0.3, -1.2, -1.0])
    a = np.cumsum(np.asarray(q))
    l_ = np.asarray(arm.length)
    expect = [np.sum(l_ * np.cos(a)), np.sum(l_ * np.sin(a))]
    np.testing.assert_allclose(exjax.tip_position(arm, q), expect, rtol=1e-12)
    np.testing.assert_allclose(exjax.tip_jacobian(arm, q), jax.jacfwd(exjax.tip_position, 1)(arm, q), rtol=1e-12)


def test_sincos_matches_numpy_to_an_ulp_and_differentiates():
    """fastmath.sincos (the kinematics' sin and cos) against NumPy's libm, and its derivative."""
    from exjax.fastmath import sincos

    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-20.0, 20.0, 200_001), rng.uniform(-1e3, 1e3, 100_000),
                        np.pi / 4 * np.arange(-40, 41), [0.0, -0.0, 1e-300]])
    s, c = jax.jit(sincos)(jnp.asarray(x))
    assert np.max(np.abs(np.asarray(s) - np.sin(x))) <= 2.3e-16
    assert np.max(np.abs(np.asarray(c) - np.cos(x))) <= 2.3e-16
    g = jax.vmap(jax.grad(lambda u: sincos(u)[0] - 2.0 * sincos(u)[1]))(jnp.asarray(x[:1000]))
    np.testing.assert_allclose(g, np.cos(x[:1000]) + 2.0 * np.sin(x[:1000]), rtol=0, atol=1e-15)


def test_com_positions_match_the_direct_formula(arm):
    """The centres of mass (the link's unit turned by com_angle) against cos and sin of
    alpha_j + com_angle_j in NumPy."""
    q, _ = random_states(50, seed=3)
    l_, d, off = (np.asarray(v) for v in (arm.length, arm.com_dist, arm.com_angle))
    for qi in np.asarray(q):
        a = np.cumsum(qi)
        joints = np.concatenate([[[0.0, 0.0]], np.cumsum(l_[:, None] * np.stack([np.cos(a), np.sin(a)], -1), 0)])
        expect = joints[:3] + d[:, None] * np.stack([np.cos(a + off), np.sin(a + off)], -1)
        np.testing.assert_allclose(kin.com_positions(arm, jnp.asarray(qi)), expect, rtol=0, atol=1e-13)


def test_mass_matrix_spd(arm):
    q, _ = random_states(200)
    for payload in (0.0, 1500.0):
        d = jax.vmap(exjax.mass_matrix, (None, 0, None))(arm, q, payload)
        np.testing.assert_allclose(d, jnp.swapaxes(d, 1, 2), atol=1e-9)
        assert float(jnp.linalg.eigvalsh(d).min()) > 0


def test_mass_matrix_is_the_hessian_of_the_kinetic_energy(arm):
    """The closed-form D against an independent reference: the Hessian in qd of the kinetic
    energy sum_i m_i |dc_i/dt|^2 / 2 + I_i w_i^2 / 2, each centre's velocity the derivative of
    ``kinematics.com_positions`` along qd (no lever or Jacobian of the closed form), and
    C qd + G of the Newton-Euler recursion against ``coriolis`` + ``gravity`` (the centre-of-mass
    Jacobians' contraction)."""
    q, qd = random_states(40, 11)
    for payload in (0.0, 1300.0):
        m = arm.mass.at[2].add(payload)

        def kinetic(qi, v):
            _, c_dot = jax.jvp(lambda x: kin.com_positions(arm, x), (qi,), (v,))
            return 0.5 * jnp.sum(m * jnp.sum(c_dot**2, axis=-1)) + 0.5 * jnp.sum(arm.inertia * kin.cumsum3(v) ** 2)

        ref = jax.vmap(lambda qi: jax.hessian(kinetic, 1)(qi, jnp.zeros(3)))(q)
        d = jax.vmap(exjax.mass_matrix, (None, 0, None))(arm, q, payload)
        np.testing.assert_allclose(d, ref, rtol=1e-12, atol=1e-12 * float(jnp.abs(ref).max()))
        cg = jax.vmap(dyn.coriolis_gravity, (None, 0, 0, None))(arm, q, qd, payload)
        sep = jax.vmap(lambda a, b: dyn.coriolis(arm, a, b, payload) + dyn.gravity(arm, a, payload))(q, qd)
        np.testing.assert_allclose(cg, sep, rtol=1e-12, atol=1e-12 * float(jnp.abs(sep).max()))


def test_ddot_minus_2c_skew(arm):
    q, qd = random_states(50, 1)

    def skew(q, qd):
        _, d_dot = jax.jvp(lambda x: exjax.mass_matrix(arm, x, 700.0), (q,), (qd,))
        return d_dot - 2 * dyn.christoffel_matrix(arm, q, qd, 700.0)

    s = jax.vmap(skew)(q, qd)
    scale = float(jnp.abs(s).max())
    assert scale > 1.0  # non-trivial
    np.testing.assert_allclose(s, -jnp.swapaxes(s, 1, 2), atol=1e-9 * scale)


def test_coriolis_newton_euler_equals_christoffel(arm):
    q, qd = random_states(50, 5)
    for payload in (0.0, 1200.0):
        ne = jax.vmap(exjax.coriolis, (None, 0, 0, None))(arm, q, qd, payload)
        ch = jax.vmap(lambda a, b: dyn.christoffel_matrix(arm, a, b, payload) @ b)(q, qd)
        np.testing.assert_allclose(ne, ch, rtol=1e-9, atol=1e-9 * float(jnp.abs(ch).max()))


def test_gravity_is_gradient_of_potential(arm):
    q, _ = random_states(20, 2)
    for payload in (0.0, 900.0):
        g_ref = jax.vmap(jax.grad(dyn.potential_energy, 1), (None, 0, None))(arm, q, payload)
        np.testing.assert_allclose(jax.vmap(exjax.gravity, (None, 0, None))(arm, q, payload), g_ref, rtol=1e-10)


def test_bias_forces_from_christoffel_and_potential(arm):
    """N = C qd + G + B, its C qd + G taken in one contraction, against the Christoffel
    matrix and the gradient of the potential energy."""
    q, qd = random_states(30, 7)
    for payload in (0.0, 1500.0):
        n = jax.vmap(dyn.bias_forces, (None, 0, 0, None))(arm, q, qd, payload)
        ref = jax.vmap(lambda a, b: dyn.christoffel_matrix(arm, a, b, payload) @ b
                       + jax.grad(dyn.potential_energy, 1)(arm, a, payload) + dyn.friction(arm, b))(q, qd)
        np.testing.assert_allclose(n, ref, rtol=1e-9, atol=1e-9 * float(jnp.abs(ref).max()))


def test_one_link_closed_form(arm):
    """Stick and bucket massless (tiny inertia): the boom is a compound pendulum."""
    one = replace(arm, mass=arm.mass.at[1:].set(0.0), inertia=arm.inertia.at[1:].set(1e-9),
                  viscous=jnp.zeros(3), coulomb=jnp.zeros(3))
    m, i, d, g = 1566.0, 14250.6, 5.16 / 2, 9.81
    for th in (-0.4, 0.2, 1.1):
        q = jnp.array([th, -1.0, -0.5])
        qdd = exjax.forward_dynamics(one, q, jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
        np.testing.assert_allclose(qdd[0], -m * g * d * np.cos(th) / (i + m * d * d), rtol=1e-6)
        np.testing.assert_allclose(exjax.mass_matrix(one, q)[0, 0], i + m * d * d, rtol=1e-9)


def test_energy_conserved_free_motion(arm):
    """tau = 0, no friction, no soil: 10 s of RK4 at 1 ms keeps E within 1e-6 of max KE."""
    free = replace(arm, viscous=jnp.zeros(3), coulomb=jnp.zeros(3))

    def deriv(y):
        qdd = exjax.forward_dynamics(free, y.q, y.qd, jnp.zeros(3), jnp.zeros(3))
        return plant.PlantState(y.qd, qdd, jnp.zeros(()), jnp.zeros(()), jnp.zeros(2)), None

    def energy(y):
        return dyn.kinetic_energy(free, y.q, y.qd) + dyn.potential_energy(free, y.q)

    @jax.jit
    def run(y0):
        def body(y, _):
            y, _ = plant.rk4_step(deriv, y, 1e-3)
            return y, (energy(y), dyn.kinetic_energy(free, y.q, y.qd))

        return jax.lax.scan(body, y0, None, length=10000)[1]

    y0 = plant.initial_state(free, jnp.array([0.4, -1.0, -1.0]), jnp.array([0.1, -0.3, 0.5]))
    e, ke = run(y0)
    e0 = energy(y0)
    drift = float(jnp.abs(e - e0).max() / ke.max())
    assert float(ke.max()) > 1e4  # the arm really falls and swings
    assert drift < 1e-6, drift


def test_integrators_reach_their_order(arm):
    """Every plant integrator converges at its order on a smooth free swing (no soil):
    halving the step divides the error at 0.2 s against RK4 at 0.125 ms by about 2^order
    (RK4 16, Heun and midpoint 4, symplectic Euler 2), and plant_steps = 2 equals two
    half steps. This is the smooth case; on the dig the soil force's fade near zero tip
    speed limits every explicit method at 1 ms (A47, benchmarks/integrators.py)."""
    from exjax.config import Integrator
    soil = default_soil()
    knots = jnp.array([3.5, 7.25])
    kc, rho = jnp.full(2, 1.5e5), jnp.full(2, 1800.0)
    y0 = plant.initial_state(arm, jnp.array([0.6, -1.0, -1.0]), jnp.array([0.2, -0.4, 0.6]))
    tau = jnp.array([2.0e5, 5.0e4, 1.0e4])
    assert float(kin.tip_position(arm, y0.q)[1]) > float(soil.ground_z) + 0.5  # no soil contact

    def run(integ, n, n_inner=1):
        def step(y, _):
            return plant.step(arm, soil, knots, kc, rho, y, tau, 0.2 / n, integ, n_inner)[0], None
        return jax.jit(lambda y: jax.lax.scan(step, y, None, length=n)[0].q)(y0)

    ref = run(Integrator.RK4, 1600)
    for integ, order in ((Integrator.RK4, 4), (Integrator.HEUN, 2), (Integrator.MIDPOINT, 2), (Integrator.RALSTON3, 3),
                         (Integrator.SYMPLECTIC_EULER, 1)):
        coarse, fine = (float(jnp.max(jnp.abs(run(integ, n) - ref))) for n in (50, 100))
        assert 0.7 * 2**order < coarse / fine < 1.4 * 2**order, (integ, coarse, fine)
    np.testing.assert_allclose(run(Integrator.MIDPOINT, 50, 2), run(Integrator.MIDPOINT, 100), rtol=0, atol=1e-12)


def test_friction_opposes_motion(arm):
    qd = jnp.array([0.3, -0.2, 0.0])
    f = exjax.friction(arm, qd)
    assert float(f[0]) > 0 and float(f[1]) < 0 and float(f[2]) == 0.0


def test_inertia_about_joint_option():
    # Table 1 read as inertia about the joint contradicts a mid-link COM (the stick's
    # 727.7 kg m^2 < 735 kg * 1.295^2 m^2): the option refuses it (docs/assumptions.md).
    with pytest.raises(ValueError):
        exjax.default_arm(inertia_about="joint")
    a = exjax.default_arm(com_fraction=0.3, inertia_about="joint")
    b = exjax.default_arm(com_fraction=0.3)
    np.testing.assert_allclose(a.inertia + a.mass * a.com_dist**2, b.inertia)
    assert kin.com_positions(a, jnp.zeros(3)).shape == (3, 2)


def test_plant_step_reports_every_stage_acceleration(arm):
    """A61's premise |a - qdd| <= M' is on every integrator stage, so `plant.step` returns qdd's
    lowest and highest over all of them (the monitor's `mismatch_stages`). Held against each
    stage's qdd recomputed by hand for RK4 (one step and two): a range of the first stage alone
    fails (a torque that swings the arm makes the stages differ by far more than round-off)."""
    soil = default_soil()
    knots = jnp.array([3.5, 7.25])
    kc, rho = jnp.full(2, 1.5e5), jnp.full(2, 1800.0)
    y0 = plant.initial_state(arm, jnp.array([0.6, -1.0, -1.0]), jnp.array([0.4, -0.8, 1.2]))
    tau, dt = jnp.array([3.0e5, 1.0e5, 3.0e4]), 1e-3

    def deriv(y):
        d, qdd, _, _ = plant.plant_derivative(arm, soil, knots, kc, rho, y, tau)
        return d, qdd

    def stages(y, h):
        k1, a1 = deriv(y)
        k2, a2 = deriv(plant._axpy(y, k1, h / 2))
        k3, a3 = deriv(plant._axpy(y, k2, h / 2))
        _, a4 = deriv(plant._axpy(y, k3, h))
        return jnp.stack([a1, a2, a3, a4])

    y_half = plant.step(arm, soil, knots, kc, rho, y0, tau, dt / 2)[0]
    for n_inner, qdds in ((1, stages(y0, dt)), (2, jnp.concatenate([stages(y0, dt / 2), stages(y_half, dt / 2)]))):
        _, (qdd0, _, _, rng) = plant.step(arm, soil, knots, kc, rho, y0, tau, dt, n_inner=n_inner)
        np.testing.assert_allclose(qdd0, qdds[0], rtol=1e-12)
        np.testing.assert_allclose(rng, jnp.stack([qdds.min(0), qdds.max(0)]), rtol=1e-12, atol=1e-12)
        assert float(jnp.max(rng[1] - rng[0])) > 1e-3  # the stages differ: the first alone would not do
