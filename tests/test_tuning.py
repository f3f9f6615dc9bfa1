"""Gradient-based tuning: gradients against finite differences, descent, gains round trip."""
import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from exjax import montecarlo as mc
from exjax import simulate as sim
from exjax import tuning as tu
from studies import worst_case
from studies._cli import run_cli


@pytest.fixture(scope="module")
def short(cfg, model):
    # 1.2 s of the dig (approach and first contact), two samples: small enough for CI.
    spec = dataclasses.replace(sim.spec_of(cfg), n_steps=12)
    key = jax.random.key(3)
    batch = jax.vmap(lambda i: mc.sample_one(model, cfg, key, i))(jnp.arange(2))
    return spec, batch


def test_gains_parametrisation_round_trip(model):
    p = tu.params_from_gains(model.ctrl.gains)
    g = tu.gains_from_params(p)
    for k in ("kp", "kv", "p11", "p12", "p22", "r"):
        np.testing.assert_allclose(getattr(g, k), getattr(model.ctrl.gains, k), rtol=1e-12)


@pytest.fixture(scope="module")
def tuner(cfg, model, short):
    """The tuner's own jitted step (studies.tune's), one program for both tests below: its
    gradient, its loss at any params, and its descent."""
    spec, _ = short
    return tu.make_step(model, cfg, spec, optax.adam(0.05))


@pytest.mark.slow
def test_gradient_matches_finite_differences(model, short, tuner):
    _, batch = short
    step, init = tuner
    p = tu.params_from_gains(model.ctrl.gains)
    state = init(p)

    def loss(q):  # the step's loss at q (the terms are evaluated at its input, before the update)
        return step(q, state, batch)[2]["loss"]

    # jitted, as the tuner runs it. Until session 19 the min-max's gradient depended on the
    # last bit of its repeated vertices (tests/test_sets.py::test_min_max_gradient_with_
    # repeated_vertices): eager and compiled code, or two forms of the strip cut, gave 0.947
    # and 0.768 for the first direction here, where the loss is smooth (central, forward and
    # backward differences agree to 1e-6 for steps of 1e-4 to 1e-6)
    g = step(p, state, batch)[3]
    rng = np.random.default_rng(0)
    leaves, tree = jax.tree_util.tree_flatten(p)
    for _ in range(2):
        v = jax.tree_util.tree_unflatten(tree, [jnp.asarray(rng.normal(size=x.shape)) for x in leaves])
        h = 1e-5
        plus = jax.tree_util.tree_map(lambda a, b: a + h * b, p, v)
        minus = jax.tree_util.tree_map(lambda a, b: a - h * b, p, v)
        fd = (loss(plus) - loss(minus)) / (2 * h)
        ad = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v)))
        assert abs(float(ad)) > 1e-6
        np.testing.assert_allclose(float(ad), float(fd), rtol=2e-3)


@pytest.mark.slow
def test_few_iterations_lower_the_objective(model, short, tuner):
    _, batch = short
    step, init = tuner
    p = tu.params_from_gains(model.ctrl.gains)
    state = init(p)
    losses = []
    for _ in range(6):
        p, state, terms, _ = step(p, state, batch)
        losses.append(float(terms["loss"]))
    assert losses[-1] < losses[0], losses


@pytest.mark.slow
def test_gains_file_round_trips_into_worst_case(tmp_path, model):
    g = tu.gains_to_json(dataclasses.replace(model.ctrl.gains, kp=model.ctrl.gains.kp * 2.0))
    f = tmp_path / "gains.json"
    f.write_text(json.dumps(dict(gains=g)))
    # the literal configuration (the fixture's gains), 4 samples in one chunk: the batch program
    # of test_worst_case's run of the same, from the compilation cache
    literal = pathlib.Path(__file__).parents[1] / "configs" / "literal.toml"
    assert run_cli(worst_case.main, ["--samples", "4", "--chunk", "4", "--seed", "3", "--config", str(literal),
                                     "--gains", str(f), "--out", str(tmp_path / "o"), "--integration-check", "0"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    np.testing.assert_allclose(s["config"]["kp"], g["kp"])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert run_cli(worst_case.main, ["--samples", "2", "--gains", str(bad), "--out", str(tmp_path / "o2")]) == 2
