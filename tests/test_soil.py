"""The soil: the paper's load torque (5), the profiles, the plan-direction feed-forward, the bucket's intake
and the elastic contact (A58) against the Dahl solution."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import exjax
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import plant
from exjax import soil as soil_mod
from exjax.params import default_soil, replace


def test_load_torque_equals_paper_triangular_form(arm):
    soil = default_soil()
    q = jnp.array([0.28, -1.5, -1.3])
    tip = exjax.tip_position(arm, q)
    soil = replace(soil, ground_z=tip[1] + 0.3)  # 0.3 m deep
    for qd in (jnp.array([0.02, 0.1, -0.2]), jnp.array([-0.05, 0.3, 0.4])):
        kc = 150000.0
        tl = soil_mod.load_torque(arm, soil, q, qd, kc)
        v = exjax.tip_jacobian(arm, q) @ qd
        speed = float(jnp.linalg.norm(v))
        h = float(soil_mod.cut_depth(soil, tip))
        ft = kc * 1.0 * h * speed / np.sqrt(speed**2 + float(soil.speed_eps) ** 2)
        alpha4 = float(jnp.sum(q))
        theta_b = np.arctan2(float(v[1]), float(v[0])) - alpha4
        ref = soil_mod.paper_load_torque(arm, q, ft, 0.25 * ft, theta_b)
        np.testing.assert_allclose(tl, ref, rtol=1e-10)
        assert float(jnp.abs(tl).max()) > 1e4


def test_soil_profile_matches_interp():
    knots = jnp.array([3.5, 4.25, 5.0, 5.75, 6.5, 7.25])
    vals = jnp.array([1.2, 2.0, 1.5, 2.4, 1.1, 1.9])
    x = jnp.linspace(2.0, 9.0, 301)
    got = jax.vmap(soil_mod.soil_profile_value, (None, None, 0))(knots, vals, x)
    np.testing.assert_allclose(got, jnp.interp(x, knots, vals), rtol=1e-12)


def test_soil_feedforward_direction_from_the_plan(arm):
    """soil_ff = plan: the computed torque's soil estimate takes its direction from the
    plan's rates, so reversing the estimated rates changes only the rigid-body terms;
    the paper's form (default) is the soil torque at the estimated rates."""
    from exjax import control as ctl
    from exjax.config import two_rate_config

    soil = replace(default_soil(), ground_z=jnp.asarray(5.0))  # the teeth deep in the soil
    q, qd_plan, acc = jnp.array([0.3, -1.2, -0.9]), jnp.array([0.05, 0.2, 0.4]), jnp.zeros(3)
    kc, m = jnp.asarray(1e5), jnp.asarray(500.0)

    def soil_part(qd_hat, qd_soil):
        full = ctl.computed_torque(arm, soil, kc, q, qd_hat, acc, m, qd_soil)
        return full - dyn.bias_forces(arm, q, qd_hat, m)

    tl_plan = soil_mod.load_torque(arm, soil, q, qd_plan, kc)
    assert float(jnp.max(jnp.abs(tl_plan))) > 1e4  # a real cutting torque
    np.testing.assert_allclose(soil_part(-qd_plan, qd_plan), tl_plan, rtol=1e-12)
    np.testing.assert_allclose(soil_part(-qd_plan, None), -tl_plan, rtol=1e-9)  # the relay: it turns round
    with pytest.raises(ValueError, match="soil_ff"):
        two_rate_config(soil_ff="measured")


def _intake_along(soil, xs, vx, depth, rho, model, m0=0.0):
    """Payload taken in along a prescribed tip path at a constant depth (explicit Euler at
    the path's 1 ms grid): the soil model alone, no arm."""
    from exjax import soil as soil_mod

    def body(c, k):
        m, f = c
        tip = jnp.array([xs[k], soil.ground_z - depth])
        dm, df = soil_mod.payload_rates(soil, tip, jnp.array([vx[k], 0.0]), rho, f, m, model)
        return (m + 1e-3 * dm, f + 1e-3 * df), None

    return jax.jit(lambda: jax.lax.scan(body, (jnp.asarray(m0), xs[0]), jnp.arange(xs.shape[0]))[0][0])()


def test_bucket_takes_in_only_freshly_cut_soil_up_to_its_capacity():
    """A55 against geometry: on flat ground the soil cut out is the depth times the cut
    front's advance, rho b h (x_0 - min x), whatever back-and-forth the teeth make on the
    way; the rule before session 13 (rho b h |v|) counts every stroke. The capacity stops
    the payload at rho V and it gets there."""
    from exjax.config import PayloadModel
    soil = replace(default_soil(), bucket_volume=jnp.asarray(np.inf))
    t = np.arange(6000) * 1e-3
    xs = 6.0 - 0.3 * t + 0.15 * np.sin(2 * np.pi * 1.5 * t)  # a drag toward the machine with a zigzag
    vx = -0.3 + 0.15 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
    assert vx.max() > 0.5  # the zigzag really goes back
    h, rho = 0.3, 1800.0
    exact = rho * soil.width * h * (xs[0] - xs.min())
    m = float(_intake_along(soil, jnp.asarray(xs), jnp.asarray(vx), h, rho, PayloadModel.FRONT))
    # the front trails the advancing teeth by a few depth_smoothing widths (5 mm): 3 cm of cut
    assert exact - float(rho * soil.width * h * 0.03) < m <= exact * (1 + 1e-6), (m, exact)
    old = float(_intake_along(soil, jnp.asarray(xs), jnp.asarray(vx), h, rho, PayloadModel.SPEED))
    assert old > 1.5 * exact  # the old rule fills on the strokes back and again forward
    full = replace(soil, bucket_volume=jnp.asarray(0.4))  # less than the 0.45 m^3 cut
    m_cap = float(_intake_along(full, jnp.asarray(xs), jnp.asarray(vx), h, rho, PayloadModel.FRONT))
    assert 0.99 * rho * 0.4 < m_cap <= rho * 0.4, m_cap


def test_elastic_contact_builds_holds_and_reverses_as_the_dahl_solution():
    """The elastic contact (A58) against the closed form of its ODE: moving at a constant
    velocity from rest, |shear| = 1 - exp(-x / delta) after a travel x, along the motion; at
    rest the force is held (1 % per s relaxation at most); after a reversal the force crosses
    zero at a travel delta ln 2; under any velocities |shear| stays <= 1; in steady sliding the
    force is the quasi-static force of (3)-(4) (``soil_force`` with no fade)."""
    soil = default_soil()
    delta = float(soil.contact_length)
    tip = jnp.array([5.0, float(soil.ground_z) - 0.3])
    u = jnp.array([-0.6, 0.1])
    speed = float(jnp.linalg.norm(u))

    def travel(shear, vel, t, n=2000):
        f = lambda s: soil_mod.shear_rate(soil, vel, s)  # noqa: E731
        step = lambda s, _: (plant.rk4_step(lambda y: (f(y), None), s, t / n)[0], None)  # noqa: E731
        return jax.lax.scan(step, shear, None, length=n)[0]

    x = 1.5 * delta
    s1 = travel(jnp.zeros(2), u, x / speed)
    np.testing.assert_allclose(jnp.linalg.norm(s1), 1 - np.exp(-x / delta), rtol=1e-6)
    np.testing.assert_allclose(s1 / jnp.linalg.norm(s1), u / speed, atol=1e-12)
    held = travel(s1, jnp.zeros(2), 1.0)
    np.testing.assert_allclose(jnp.linalg.norm(held) / jnp.linalg.norm(s1), np.exp(-1e-4 / delta), rtol=1e-9)
    full = travel(jnp.zeros(2), u, 20 * delta / speed)
    kc = 2.0e5
    quasi_static = soil_mod.soil_force(replace(soil, speed_eps=jnp.asarray(1e-9)), tip, u, kc)
    np.testing.assert_allclose(soil_mod.elastic_force(soil, tip, full, kc), quasi_static, rtol=1e-7)
    # reversal: the component along the new direction is 1 - 2 exp(-x / delta), zero at delta ln 2
    back = travel(full, -u, delta * np.log(2) / speed)
    assert float(jnp.linalg.norm(back)) < 1e-6
    rng = np.random.default_rng(3)
    s = full
    for v in rng.normal(scale=0.5, size=(200, 2)):
        s = travel(s, jnp.asarray(v), 0.02, n=20)
        assert float(jnp.linalg.norm(s)) <= 1.0 + 1e-12
    # another contact length, through the configuration: the build-up scales with it
    from exjax import simulate as sim
    from exjax.config import two_rate_config
    soil2 = sim.soil_of(two_rate_config(contact_length=0.02))
    s2 = jax.lax.scan(lambda s, _: (plant.rk4_step(lambda y: (soil_mod.shear_rate(soil2, u, y), None), s,
                                                    x / speed / 2000)[0], None), jnp.zeros(2), None, length=2000)[0]
    np.testing.assert_allclose(jnp.linalg.norm(s2), 1 - np.exp(-x / 0.02), rtol=1e-6)
    # finite gradients at rest (the floor under |u|)
    g = jax.grad(lambda v: soil_mod.shear_rate(soil, v, s1)[0])(jnp.zeros(2))
    assert bool(jnp.all(jnp.isfinite(g)))


def test_elastic_contact_is_integrable_at_the_plants_step(arm):
    """Why the elastic contact (A58): the arm pushed into the soil under a torque that
    alternates every 1 ms, its teeth nearly at rest. The fading force (speed_eps = 1 cm/s,
    k_c b h / eps of damping: lambda dt ~ 30 at 1 ms) leaves RK4 at 1 ms far from RK4 at
    0.05 ms (measured: by 11x the motion); the elastic contact's RK4 at 1 ms is within 1 % of
    its own fine step (0.1 %)."""
    from exjax.config import SoilContact
    soil = default_soil()
    knots = jnp.array([3.5, 7.25])
    kc, rho = jnp.full(2, 2.4e5), jnp.full(2, 1800.0)
    q0 = jnp.array([0.28, -1.5, -1.3])
    soil = replace(soil, ground_z=kin.tip_position(arm, q0)[1] + 0.3)  # 0.3 m deep
    hold = dyn.gravity(arm, q0)
    taus = hold + jnp.array([2e4, 1.5e4, 8e3]) * jnp.where(jnp.arange(300) % 2 == 0, 1.0, -1.0)[:, None]

    def run(contact, n_inner):
        def sub(y, tau):
            y1, _ = plant.step(arm, soil, knots, kc, rho, y, tau, 1e-3, n_inner=n_inner, contact=contact)
            return y1, y1.q
        y0 = plant.initial_state(arm, q0, jnp.zeros(3))
        return jax.jit(lambda y: jax.lax.scan(sub, y, taus)[1])(y0)

    errs = {}
    for contact in SoilContact:
        coarse, fine = run(contact, 1), run(contact, 20)
        moved = float(jnp.max(jnp.abs(fine - q0)))
        assert moved > 1e-4  # the teeth do move
        errs[contact] = float(jnp.max(jnp.abs(coarse - fine))) / moved
    assert errs[SoilContact.ELASTIC] < 0.01 and errs[SoilContact.FADE] > 1.0, errs
