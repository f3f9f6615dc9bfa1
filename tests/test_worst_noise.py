"""Constructed worst-case noise (exjax.worst_noise): the sign pattern of a quantity's
impulse response attains N times its l1 norm at the target substep, checked in the loop's
own observer functions, noise layout and order, and in the full two-rate loop."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exjax import observer as obs_mod
from exjax import simulate as sim
from exjax import worst_noise as wn
from exjax.config import two_rate_config

ALPHA, BETA, DT = 0.05, 0.002, 1e-3
KP, KV = np.array([900.0, 1800.0, 8100.0]), np.array([60.0, 85.0, 180.0])
N = np.deg2rad(0.5)
N_STEPS, N_SUB = 20, 100  # 2 s of 1 ms substeps: longer than the observer's memory (1.4 s)


def run_linear(noise):
    """The inner loop with the plant following its command exactly (m = 0), the plan at
    rest at 0, written with the loop's observer.predict / correct: per substep the
    observer's part of eta, e and e_dot (at the substep's start). noise (n_steps, n_sub, 3)."""
    q, qd, th, thd, a_prev = (np.zeros(3) for _ in range(5))
    rec = {k: [] for k in wn.QUANTITIES + ("rate",)}
    for y_noise in noise.reshape(-1, 3):  # period-major: substep k n_sub + j
        th, thd = obs_mod.correct(*obs_mod.predict(th, thd, a_prev, DT), q + y_noise, ALPHA, BETA, DT)
        a = KP * (0.0 - th) + KV * (0.0 - thd)
        rec["eta"].append(KP * (th - q) + KV * (thd - qd))
        rec["e"].append(-q), rec["edot"].append(-qd), rec["rate"].append(thd - qd)
        q, qd, a_prev = q + DT * qd + 0.5 * DT**2 * a, qd + DT * a, a
    return {k: np.asarray(v) for k, v in rec.items()}


@pytest.fixture(scope="module")
def taps():
    return wn.responses(ALPHA, BETA, KP, KV, DT, N_STEPS * N_SUB)


@pytest.mark.parametrize("quantity", wn.QUANTITIES)
def test_pattern_attains_the_l1_bound_and_nothing_exceeds_it(taps, quantity):
    rng = np.random.default_rng(3)
    base = rng.uniform(-N, N, (N_STEPS, N_SUB, 3))
    t = np.array([1700, 1523, 1999])
    s = np.array([1.0, -1.0, 1.0])
    bound = N * wn.gain(taps[quantity], t)
    y = run_linear(wn.construct(base, taps[quantity], t, s, N))[quantity]
    np.testing.assert_allclose(s * y[t, np.arange(3)], bound, rtol=1e-7)
    # random noise inside the bound never exceeds it, and falls far short of it
    for _ in range(5):
        y = run_linear(rng.uniform(-N, N, base.shape))[quantity]
        assert np.all(np.abs(y[t, np.arange(3)]) <= bound * (1 + 1e-9))
        assert np.all(np.abs(y[t, np.arange(3)]) < 0.5 * bound)
    # the pattern one substep off target attains less (the index is the loop's)
    y = run_linear(wn.construct(base, taps[quantity], t - 1, s, N))[quantity]
    assert np.all(s * y[t, np.arange(3)] < bound * (1 - 1e-6))


def test_relay_pattern_attains_the_rate_bound_and_turns_the_estimated_tip_velocity():
    """The relay pattern (benchmarks.relay_probe): the rate error's taps attain N sum |h| at the
    target in the loop's own observer functions, and relay_signs picks, of the 8 sign patterns
    of a rate error at that extreme, the one that turns J (qd + eps1) most against J qd."""
    from exjax import kinematics as kin
    from exjax.params import default_arm

    taps = wn.rate_taps(ALPHA, BETA, DT, N_STEPS * N_SUB)
    t, s = np.array([1700, 1523, 1999]), np.array([1.0, -1.0, 1.0])
    y = run_linear(wn.construct(np.zeros((N_STEPS, N_SUB, 3)), taps, t, s, N))["rate"]
    np.testing.assert_allclose(s * y[t, np.arange(3)], N * wn.gain(taps, t), rtol=1e-7)
    rng = np.random.default_rng(4)
    arm, reach = default_arm(), N * np.abs(taps).sum(axis=0)
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T  # (8, 3)
    for _ in range(20):
        q, qd = np.array([0.5, -1.2, -1.0]) + rng.uniform(-0.4, 0.4, 3), rng.uniform(-0.6, 0.6, 3)
        jac = np.asarray(kin.tip_jacobian(arm, q))
        v = jac @ qd
        along = [v @ (jac @ (qd + reach * sg)) for sg in signs]
        assert v @ (jac @ (qd + reach * wn.relay_signs(jac, qd))) == pytest.approx(min(along), rel=1e-12)


def test_targets_take_the_largest_and_its_sign():
    q = np.zeros((3, 4, 3))
    q[1, 2, 0], q[2, 0, 1], q[1, 1, 2], q[0, 3, 2] = -5.0, 2.0, 1.0, 9.0
    t, s = wn.targets(q, period=1)
    assert list(t) == [6, 4, 5] and list(s) == [-1.0, 1.0, 1.0]
    t, s = wn.targets(q)
    assert list(t) == [6, 8, 3] and list(s) == [-1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="outside the dig"):
        wn.construct(np.zeros((3, 4, 3)), np.ones((2, 3)), np.array([0, 0, 12]), np.ones(3), 1.0)


def test_in_the_two_rate_loop_the_observer_part_reaches_its_noise_bound():
    """The full loop (1 ms substeps, soil, payload, sets, delta_a): the pattern aimed at
    1.2 s, in free space, drives the inner observer's part of eta there to at least 90 % of
    its noise-only l1 bound on every joint; the random noise it replaced stays below a third."""
    cfg = two_rate_config(mode="bucket")
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), n_steps=13, diagnostics=True)
    base = sim.nominal_sample(model, spec, jax.random.key(5))
    g = model.ctrl.gains
    taps = wn.responses(cfg.observer_alpha, cfg.observer_beta, np.asarray(g.kp), np.asarray(g.kv),
                        spec.ts / spec.n_sub, spec.n_steps * spec.n_sub)
    t = np.full(3, 1200)
    bound = np.asarray(model.noise_true) * wn.gain(taps["eta"], t)
    worst = dataclasses.replace(base, noise=wn.construct(base.noise, taps["eta"], t, np.ones(3),
                                                         np.asarray(model.noise_true)))
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)]), base, worst)
    out = jax.jit(jax.vmap(sim.rollout, (None, 0, None)), static_argnums=2)(model, both, spec)
    eps = np.asarray(out.eps_sub).reshape(2, -1, 2, 3)[:, t[0]]  # (2, 2, 3) the corrected error at t*
    part = np.asarray(g.kp) * eps[:, 0] + np.asarray(g.kv) * eps[:, 1]
    assert np.all(part[1] >= 0.9 * bound), (part[1] / bound)
    assert np.all(np.abs(part[0]) < bound / 3), (part[0] / bound)
    assert bool(np.all(np.asarray(out.contained)[1])), "the set lost the true state"
