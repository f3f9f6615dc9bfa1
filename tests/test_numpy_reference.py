"""An independent NumPy implementation of the single-rate loop agrees with the JAX rollout
over the approach and the start of the cut (the literal loop later diverges, which
amplifies round-off)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_batch

from benchmarks.numpy_baseline import numpy_rollout
from exjax import simulate as sim


@pytest.mark.slow
def test_numpy_loop_agrees_with_jax_rollout(model, spec):
    s = jax.tree_util.tree_map(lambda a: a[0], make_batch(model, 1, seed=7))
    out = sim.as_arrays(jax.jit(sim.rollout, static_argnums=2)(model, s, spec))
    noise = out["q_meas"] - out["q"]
    n = 20
    ref = numpy_rollout(model, np.asarray(s.kc), np.asarray(s.rho), noise, np.asarray(s.x0), n_steps=n)
    # to the first contact (step 13) to round-off; after it the literal loop amplifies
    # round-off about 100x per step for three steps (a 1e-13 relative change of k_c moves q
    # by 5e-11 rad at step 15), through the cut front's 5 mm step (A55): 2e-5 rad there, 35x
    # below the 7e-4 rad that the other payload rule (SPEED) in the JAX loop gives
    np.testing.assert_allclose(ref["q"][:13], out["q"][:13], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(ref["q"], out["q"][:n], rtol=0, atol=2e-5)
    np.testing.assert_allclose(ref["set_support"][:13], out["set_support"][:13], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ref["cost_bound"], out["cost_bound"][:n], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(ref["delta_a"], out["delta_a"][:n], rtol=1e-4, atol=1e-9)


@pytest.mark.slow
def test_numpy_two_rate_loop_agrees_with_jax_rollout():
    """The same for the two-rate default (observer, computed torque and the payload estimate
    at every 1 ms substep) over the first 2.5 s of the dig, into the soil, at a contact length
    other than the nominal (the sample's, A59); and with the soil estimate as a known shift
    (A71, opt-in), whose sets then differ from the default's."""
    import dataclasses

    from exjax.config import two_rate_config

    cfg = two_rate_config()
    assert cfg.payload_estimate == "estimated" and cfg.soil_contact == "elastic"  # the modes the NumPy loop runs
    model = sim.build_model(cfg)
    n = 25
    supports = []
    for shift in (False, True):
        spec = dataclasses.replace(sim.spec_of(cfg), n_steps=n, soil_shift=shift)
        s = jax.tree_util.tree_map(lambda a: a[0], make_batch(model, 1, seed=7, spec=spec))
        s = dataclasses.replace(s, contact_length=jnp.asarray(0.017))
        out = sim.as_arrays(jax.jit(sim.rollout, static_argnums=2)(model, s, spec))
        ref = numpy_rollout(model, np.asarray(s.kc), np.asarray(s.rho), np.asarray(s.noise), np.asarray(s.x0),
                            n_steps=n, n_sub=cfg.n_sub, ts=cfg.ts, two_rate=True, elastic=True, contact_length=0.017,
                            rate_strip=cfg.rate_strip, soil_shift=shift)
        assert cfg.rate_strip  # the default cuts each prediction by its samples' e_dot interval (A61)
        assert np.abs(out["q"][-1] - out["q"][0]).max() > 1e-3  # the arm moved
        assert out["depth"].max() > 0.05 and out["payload"][-1] > 10  # it cut and filled the bucket
        np.testing.assert_allclose(ref["q"], out["q"], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(ref["set_support"], out["set_support"], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(ref["cost_bound"], out["cost_bound"], rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(ref["delta_a"], out["delta_a"], rtol=1e-4, atol=1e-9)
        supports.append(out["set_support"])
    assert np.abs(supports[1] - supports[0]).max() > 1e-3  # the shift was taken: the sets moved
