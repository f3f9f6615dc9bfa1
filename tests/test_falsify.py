"""Adversarial search (exjax.falsify): explicit realisations, objectives and searches."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exjax import falsify as fz
from exjax import search
from exjax import montecarlo as mc
from exjax import observer as obs_mod
from exjax import simulate as sim
from exjax.config import two_rate_config

N_STEPS = 14  # 1.4 s: the free-space window of the observer objective (1.0-1.3 s) included


@pytest.fixture(scope="module")
def short():
    """Two-rate loop at 10 ms inner steps over a short horizon (small and quick to compile);
    the quasi-static soil force, as the elastic contact needs a 1 ms plant step (A58)."""
    cfg = two_rate_config(mode="bucket", n_sub=10, soil_contact="fade", contact_length_spread=1.0)
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), n_steps=N_STEPS)
    return cfg, model, spec


@pytest.mark.slow
def test_sampler_makes_the_realisation_the_loop_consumes(short):
    cfg, model, spec = short
    s = mc.sample_one(model, cfg, jax.random.key(0), 3, spec)
    assert s.noise.shape == (N_STEPS, cfg.n_sub, 3)
    mid, half = fz.box(cfg, model, spec)
    assert fz.inside(mid, half, s)
    # sample = f(seed, index): the same index gives the same arrays, another index others
    again = mc.sample_one(model, cfg, jax.random.key(0), 3, spec)
    other = mc.sample_one(model, cfg, jax.random.key(0), 4, spec)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(again)))
    assert not np.array_equal(s.noise, other.noise)


@pytest.mark.slow
def test_saved_realisation_reruns_bit_for_bit(short, tmp_path):
    cfg, model, spec = short
    s = mc.sample_one(model, cfg, jax.random.key(1), 0, spec)
    fn = jax.jit(sim.rollout, static_argnums=2)
    _, red = fz.replay(model, spec, s, fn)
    fz.save_realisation(tmp_path / "r.npz", s, objective="bucket", value=1.5)
    s2, meta = fz.load_realisation(tmp_path / "r.npz")
    _, red2 = fz.replay(model, spec, s2, fn)
    assert meta == {"objective": "bucket", "value": 1.5}
    for k in red:
        np.testing.assert_array_equal(red[k], red2[k], err_msg=k)
    # and a searched point written through unit coordinates lands on the same arrays
    mid, half = fz.box(cfg, model, spec)
    u = fz.to_unit(mid, half, s2)
    assert float(jnp.max(jnp.abs(u.noise))) <= 1.0


class _Recording(fz.Evaluator):
    """An evaluator that records every realisation it is asked to run."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.seen_forward, self.seen_unit = [], []

    def forward(self, samples):
        self.seen_forward.append(jax.tree_util.tree_map(np.asarray, samples))
        return super().forward(samples)

    def grad(self, objective, u):
        self.seen_unit.append(jax.tree_util.tree_map(np.asarray, u))
        return super().grad(objective, u)


@pytest.fixture(scope="module")
def evaluator(short):
    """One recording evaluator for this file's tests of the searches' gradient program: its
    single-premise program (``fz.PREMISE_PROGRAM``) compiles once."""
    cfg, model, spec = short
    ev = _Recording(model, cfg, spec, batch=4, starts=2)
    ev.grad_cost = 3.0  # fixed here: the budget split is not what these tests measure
    return ev


@pytest.mark.slow
def test_objective_gradients_match_finite_differences(short, evaluator):
    """Every objective's smooth score differentiated along a random direction, against central
    differences. Forward mode (one jvp program for all objectives, its primal output the
    differences' values: compiling a reverse-mode Jacobian of them all took most of this
    test's 87 s); the search's own reverse-mode program (``Evaluator.grad``) is then held to
    the same directional derivative, to round-off, for the single-premise objectives."""
    cfg, model, spec = short
    mid, half = fz.box(cfg, model, spec)
    names = list(fz.OBJECTIVES)

    def scores_exact(u):  # the smooth scores and the profiles' exact values, from one rollout
        out = sim.rollout(model, fz.from_unit(mid, half, u), spec)
        red = mc.reduce_rollout(out)
        return (jnp.stack([fz.OBJECTIVES[k].smooth(out) for k in names]),
                jnp.stack([fz.OBJECTIVES[k].exact(red) for k in ("eta_profile", "edot_profile")]))

    key = jax.random.key(5)
    s = mc.sample_one(model, cfg, key, 0, spec)
    u = jax.tree_util.tree_map(lambda a: 0.8 * a, fz.to_unit(mid, half, s))  # strictly inside the box
    leaves, tree = jax.tree_util.tree_flatten(u)
    ks = jax.random.split(jax.random.key(6), len(leaves))
    d = jax.tree_util.tree_unflatten(tree, [jax.random.normal(k, jnp.shape(x)) for k, x in zip(ks, leaves)])
    f = jax.jit(lambda u: jax.jvp(scores_exact, (u,), (d,)))
    (smooth, exact), (ad, _) = f(u)
    h = 1e-6
    plus = f(jax.tree_util.tree_map(lambda a, b: a + h * b, u, d))[0][0]
    minus = f(jax.tree_util.tree_map(lambda a, b: a - h * b, u, d))[0][0]
    fd = (plus - minus) / (2 * h)
    for i, k in enumerate(names):
        assert np.isfinite(float(ad[i])), k
        np.testing.assert_allclose(float(ad[i]), float(fd[i]), rtol=2e-3, atol=1e-6 * (1 + abs(float(fd[i]))),
                                   err_msg=k)
    assert np.all(np.abs(np.asarray(ad)[[names.index(k) for k in ("bucket", "containment", "eta", "observer",
                                                                   "eta_profile", "edot_profile")]])
                  > 0), "the objectives must depend on the realisation"
    # the profile objectives' surrogates are their exact values (a mean of logs is smooth)
    np.testing.assert_allclose(np.asarray(exact), np.asarray(smooth)[[names.index("eta_profile"),
                                                                      names.index("edot_profile")]], rtol=1e-12)
    # reverse mode, as the search runs it: the gradient of two starts (u and another point)
    # dotted with d is the jvp's directional derivative, for each single-premise objective
    both = jax.tree_util.tree_map(lambda a: jnp.stack([a, -0.5 * a]), u)
    premises = [k for k in names if fz.OBJECTIVES[k].column is not None]
    assert len(premises) >= 4
    for k in premises:
        val, _, g = evaluator.grad(fz.OBJECTIVES[k], both)
        rev = sum(jnp.vdot(x[0], y) for x, y in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(d)))
        np.testing.assert_allclose(val[0], float(smooth[names.index(k)]), rtol=1e-12, err_msg=k)
        np.testing.assert_allclose(float(rev), float(ad[names.index(k)]), rtol=1e-9, atol=1e-12, err_msg=k)
    assert len(evaluator._grad) == 1


@pytest.mark.slow
def test_every_searched_realisation_stays_in_its_ranges(short, evaluator):
    ev = evaluator
    ev.seen_forward.clear(), ev.seen_unit.clear()  # this test's calls only
    obj = fz.OBJECTIVES["premise_accel"]
    for method, budget in (("gradient", 26), ("cmaes", 12), ("random", 8)):
        res = search.RUNNERS[method](ev, obj, budget, seed=0, lr=0.5)
        assert res.sims_used <= budget
        assert np.isfinite(res.best_value)
        assert fz.inside(ev.mid, ev.half, res.best)
    # every single-premise objective (and "payload") runs in one compiled gradient program,
    # its column an argument; each start's score is its own column's smooth max (>= the exact
    # max, within t log(n_steps))
    res = search.RUNNERS["gradient"](ev, fz.OBJECTIVES["payload"], 10, seed=1, lr=0.5)
    assert fz.inside(ev.mid, ev.half, res.best) and list(ev._grad) == [fz.PREMISE_PROGRAM]
    u = ev.seen_unit[-1]
    vals = []
    for name in ("premise_accel", "premise_depth", "premise_observer_rate", "payload"):
        o = fz.OBJECTIVES[name]
        val, red, _ = ev.grad(o, u)
        exact = np.asarray(o.exact(red))
        assert np.all(exact <= val + 1e-12) and np.all(val <= exact + 0.005 * np.log(N_STEPS) + 1e-12), name
        vals.append(val)
    assert len(ev._grad) == 1
    # on this short loop the columns' maxima lie within the smooth max's slack of each other, so
    # the bounds alone need not tell them apart: the four scores must differ (a program that
    # ignored the column would return one score for all four)
    v = np.stack(vals)  # (4 objectives, starts)
    assert np.all(np.abs(v[:, None] - v[None, :])[~np.eye(4, dtype=bool)] > 1e-9)
    assert len(ev.seen_unit) >= 3  # several projected steps, some pushed against the box
    for u in ev.seen_unit:
        assert all(np.all(np.abs(x) <= 1.0) for x in jax.tree_util.tree_leaves(u))
    for batch in ev.seen_forward:
        for i in range(batch.kc.shape[0]):
            assert fz.inside(ev.mid, ev.half, jax.tree_util.tree_map(lambda a: a[i], batch))


def test_gradient_attains_the_observer_l1_bound_and_beats_random():
    """The inner observer's error recursion driven by noise alone: the worst |Kp eps0 +
    Kv eps1| after L substeps is N times the l1 norm of its impulse response (closed
    form, docs/estimator.md); gradient ascent finds it, random sampling does not."""
    alpha, beta, dt, kp, kv, L = 0.05, 0.002, 1e-3, 900.0, 60.0, 150
    nb = np.deg2rad(0.5)
    a, _, bn = obs_mod.matrices(alpha, beta, dt)
    c = np.array([kp, kv])

    def value(n):
        def step(eps, ni):
            return jnp.asarray(a) @ eps + jnp.asarray(bn) * ni, None
        eps, _ = jax.lax.scan(step, jnp.zeros(2), n)
        return jnp.abs(jnp.dot(jnp.asarray(c), eps))

    bound = nb * sum(abs(c @ np.linalg.matrix_power(a, l) @ bn) for l in range(L))
    obj = fz.Objective("toy", "rad/s^2", "max", lambda r: r["value"], None)
    ev = fz.FunctionEvaluator(lambda n: dict(value=value(n), finite=jnp.isfinite(value(n))), value,
                              np.zeros(L), np.full(L, nb), batch=16, starts=4)
    ev.grad_cost = 2.0
    budget = 16 + 4 * 2.0 * 12
    g = search.run_gradient(ev, obj, budget, seed=0, lr=0.3)
    r = search.run_random(ev, obj, budget, seed=0)
    assert g.best_value <= bound * (1 + 1e-12)
    assert g.best_value >= 0.99 * bound, (g.best_value, bound)
    assert r.best_value < 0.8 * bound and g.best_value > r.best_value


@pytest.mark.slow
def test_saved_boundary_realisation_stays_within_round_off():
    """A finding of the adversarial search (docs/findings.md): on configs/two_rate.toml the gradient
    drove the containment margin to -8.2e-13 at t = 0 (boom), with the angle noise at
    exactly its bound and the initial error at its edge: the true state sits on the
    boundary of the strip and the initial set, which are exact, and round-off puts it a
    hair outside. The containment check's round-off allowance (1e-9 rad, A20) covered it;
    since session 6 the strip and the initial set are rounded outward by 1e-12
    (simulate.ROUND_OUT), so the margin there is positive, by about that much."""
    import pathlib

    cfg = two_rate_config()
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), n_steps=2)
    s, meta = fz.load_realisation(pathlib.Path(__file__).parent / "data" / "containment_boundary_two_rate.npz")
    assert meta["objective"] == "containment" and meta["value"] < 0
    out, red = fz.replay(model, spec, s)
    m = out["margin"]
    k, j = np.unravel_index(np.argmin(m), m.shape)
    assert meta["value"] < 0  # what the search found before the outward rounding
    half_extent = np.deg2rad(cfg.noise_deg)  # the margin's scale: the strip's half-width
    assert 0.0 <= float(m[k, j]) * half_extent < 1e-11  # on the boundary, now inside it [rad]
    assert bool(np.all(out["contained"])) and int(red["containment_violations"]) == 0
    assert abs(float(np.asarray(s.noise)[k, 0, j])) == pytest.approx(np.deg2rad(cfg.noise_deg), rel=1e-12)
    mid, half = fz.box(cfg, model, sim.spec_of(cfg))
    assert fz.inside(mid, half, s)


@pytest.mark.slow
def test_saved_premise_breaks_are_counted_and_void_the_claim():
    """A finding of session 22 (docs/findings.md, docs/estimator.md): on the default, a gradient
    search of the premise objective (8000 simulation-equivalents) found a realisation inside
    every stated range whose cut depth (the true or the estimated state's) reached 0.551 m at
    t = 5.4-5.5 s against the envelope's 0.540 m (plan +- 5 periods + 20 cm): a premise of the
    structured Omega_eta broken by admissible inputs. The analyser must count it and must not
    call the guarantee held for it; nothing else broke (containment, eta, w_k held). With the
    margin raised to 30 cm (A64, today's default) the same realisation keeps the premise."""
    import pathlib

    from studies.adversarial import searched_masks

    cfg = two_rate_config(eta_depth_margin=0.2)  # the default it was found on (session 22, before A64)
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    s, meta = fz.load_realisation(pathlib.Path(__file__).parent / "data" / "depth_premise_broken_two_rate.npz")
    assert meta["objective"] == "premise" and meta["value"] > 1
    mid, half = fz.box(cfg, model, spec)
    assert fz.inside(mid, half, s)  # inside the soil, noise, initial-error and contact ranges
    fn = jax.jit(sim.rollout, static_argnums=2)  # one program for every replay here (the models differ in values only)
    out, red = fz.replay(model, spec, s, fn)
    depth_ratio = out["depth_peak"] / np.asarray(model.bounds.depth_bound)[: out["depth_peak"].shape[0]]
    broke = np.flatnonzero(~out["depth_in"])
    assert broke.size and np.all(depth_ratio[broke] > 1.0) and 1.01 < depth_ratio.max() < 1.03
    assert 5.3 < float(out["t"][broke[-1]]) < 5.6
    assert int(red["depth_violations"]) > 0
    # the per-premise ratios name the depth, and its own objective calls the run falsified
    depth = fz.OBJECTIVES["premise_depth"]
    np.testing.assert_allclose(float(depth.exact(red)), depth_ratio.max(), rtol=1e-12)
    assert bool(depth.falsified(red)) and not bool(fz.OBJECTIVES["premise_accel"].falsified(red))
    np.testing.assert_array_equal(out["premise_ratio"], out["premise_ratios"].max(axis=-1))
    # the path the adversarial verdict takes: this realisation is counted as one that broke a premise

    counts, broken, bad = searched_masks({k: np.asarray(v)[None] for k, v in red.items()},
                                         jax.tree_util.tree_map(lambda x: np.asarray(x)[None], s), cfg)
    assert counts["samples_deeper_than_envelope"] == 1 and counts["samples_any_broken"] == 1
    assert bool(broken[0]) and not bool(bad[0])
    assert bool(np.all(out["contained"])) and bool(np.all(out["eta_in"])) and bool(np.all(out["w_in"]))
    today = two_rate_config()
    assert today.eta_depth_margin == 0.3
    model_today = sim.build_model(today)
    out, red = fz.replay(model_today, sim.spec_of(today), s, fn)
    assert bool(np.all(out["depth_in"])) and int(red["depth_violations"]) == 0 and float(red["max_premise_ratio"]) < 1
    # session 23 (A65): searches of single premises broke the bucket's stated |a| <= 250 rad/s^2
    # and observer rate error <= 300 deg/s (the observer angle reached 0.997 of 5 deg); the
    # bucket's are now 300, 360 deg/s and 6 deg. Each realisation, replayed on the bounds it was
    # found on, breaks its premise, is counted and voids the claim; on today's it keeps them all
    # Session 24 (A66): a longer search (16000) broke the stick's |a| <= 60 (60.27 at t = 3.5 s), now 72
    before = dict(accel_bound=(60.0, 60.0, 250.0), observer_angle_bound_deg=(1.5, 1.5, 5.0),
                  observer_rate_bound_deg=(60.0, 100.0, 300.0))
    old, a65 = two_rate_config(**before), two_rate_config(accel_bound=(60.0, 60.0, 300.0))
    model_old, model_a65 = sim.build_model(old), sim.build_model(a65)
    for name, premise, mask, found_on, model_found in (
            ("accel", "premise_accel", "samples_accel_above_stated", old, model_old),
            ("observer_rate", "premise_observer_rate", "samples_observer_error_above_stated", old, model_old),
            ("stick_accel", "premise_accel", "samples_accel_above_stated", a65, model_a65)):
        s, meta = fz.load_realisation(pathlib.Path(__file__).parent / "data" / f"{name}_premise_broken_two_rate.npz")
        assert meta["objective"] == premise and meta["value"] > 1 and fz.inside(mid, half, s)
        out, red = fz.replay(model_found, spec, s, fn)
        assert 1.0 < float(fz.OBJECTIVES[premise].exact(red)) < 1.02 and bool(fz.OBJECTIVES[premise].falsified(red))
        counts, broken, _ = searched_masks({k: np.asarray(v)[None] for k, v in red.items()},
                                           jax.tree_util.tree_map(lambda x: np.asarray(x)[None], s), found_on)
        assert counts[mask] == 1 and bool(broken[0])
        assert bool(np.all(out["contained"])) and bool(np.all(out["w_in"]))  # the sets held; the claim did not
        out, red = fz.replay(model_today, spec, s, fn)
        assert float(red["max_premise_ratio"]) < 1 and not bool(fz.OBJECTIVES[premise].falsified(red))
    # Session 24 (A67): on configs/paper_target.toml, never searched one premise at a time before,
    # the same searches broke its depth margin (20 cm), the bucket's |a| <= 300 and its observer
    # bounds (6 deg, 400 deg/s) within 2600-5500 simulations; today's file keeps them
    from studies._cli import load_config

    root = pathlib.Path(__file__).parents[1]
    target = load_config(root / "configs" / "paper_target.toml")
    found_on = dataclasses.replace(target, eta_depth_margin=0.2, accel_bound=(60.0, 150.0, 300.0),
                                   observer_angle_bound_deg=(1.5, 3.0, 6.0),
                                   observer_rate_bound_deg=(60.0, 200.0, 400.0)).validate()
    spec_t = sim.spec_of(target)
    model_t, model_found = sim.build_model(target), sim.build_model(found_on)
    mid_t, half_t = fz.box(target, model_t, spec_t)
    for name in ("depth", "accel", "observer_rate", "observer_angle"):
        s, meta = fz.load_realisation(root / "tests" / "data" / f"paper_target_{name}_premise_broken.npz")
        premise = fz.OBJECTIVES[f"premise_{name}"]
        assert meta["objective"] == premise.name and meta["value"] > 1 and fz.inside(mid_t, half_t, s)
        out, red = fz.replay(model_found, spec_t, s, fn)
        assert 1.0 < float(premise.exact(red)) < 1.05 and bool(premise.falsified(red)), name
        assert bool(np.all(out["contained"])) and bool(np.all(out["w_in"])) and bool(np.all(out["eta_in"]))
        out, red = fz.replay(model_t, spec_t, s, fn)
        assert float(red["max_premise_ratio"]) < 1, name
    # a longer search (2 x 12000, seed 131) broke the bucket's raised 430 rad/s^2 too (430.1): not
    # raised again; today's file does not cover it, and the analyser must say so
    s, meta = fz.load_realisation(root / "tests" / "data" / "paper_target_a67_accel_premise_broken.npz")
    assert meta["objective"] == "premise_accel" and fz.inside(mid_t, half_t, s)
    out, red = fz.replay(model_t, spec_t, s, fn)
    accel = fz.OBJECTIVES["premise_accel"]
    assert 1.0 < float(accel.exact(red)) < 1.001 and bool(accel.falsified(red))
    counts, broken, _ = searched_masks({k: np.asarray(v)[None] for k, v in red.items()},
                                       jax.tree_util.tree_map(lambda x: np.asarray(x)[None], s), target)
    assert counts["samples_accel_above_stated"] == 1 and bool(broken[0])
    assert bool(np.all(out["contained"])) and bool(np.all(out["w_in"])) and bool(np.all(out["eta_in"]))
    # Session 29 (A69): gradient ascent of the payload objective from session 28's constructed-noise
    # near miss (0.913) broke A68's |dm| <= 0.9 m + 100 kg (1.75: an estimate of 1295 kg at a true
    # 434 kg), so A68 is withdrawn; ascent of the stick's observer angle from that realisation then
    # broke A41's stated 1.5 deg (1.67) and 100 deg/s (1.63) and the stick's |a| <= 72 on today's
    # default. Not raised (each raise was overtaken): the analyser must count them and not call the
    # guarantee held; the sets and the tube held in both
    a68 = two_rate_config(payload_error_affine=(0.9, 100.0))
    model_a68 = sim.build_model(a68)
    for name, found_on, model_found, premise, mask, lo, hi in (
            ("payload_affine_a68", a68, model_a68, "payload", "samples_payload_error_above_stated", 1.7, 1.8),
            ("stick_observer_angle", today, model_today, "premise_observer_angle",
             "samples_observer_error_above_stated", 1.6, 1.7)):
        s, meta = fz.load_realisation(root / "tests" / "data" / f"{name}_broken_two_rate.npz")
        assert meta["objective"] == premise and meta["value"] > 1 and fz.inside(mid, half, s)
        out, red = fz.replay(model_found, spec, s, fn)
        assert lo < float(fz.OBJECTIVES[premise].exact(red)) < hi and bool(fz.OBJECTIVES[premise].falsified(red))
        counts, broken, bad = searched_masks({k: np.asarray(v)[None] for k, v in red.items()},
                                             jax.tree_util.tree_map(lambda x: np.asarray(x)[None], s), found_on)
        assert counts[mask] == 1 and bool(broken[0]) and not bool(bad[0]), name
        assert bool(np.all(out["contained"])) and bool(np.all(out["w_in"])) and bool(np.all(out["eta_in"]))
        assert float(np.max(red["max_tube_ratio"])) <= 1.0 + 1e-9
    # the stick's observer error: 2.5 deg of 1.5 and 163 deg/s of 100
    eps = np.rad2deg(np.asarray(out["eps_peak"]).max(axis=0))
    assert 2.4 < eps[0, 1] < 2.6 and 155 < eps[1, 1] < 170
    # and A68's realisation on today's default keeps the payload premise (0.72 of the constant 1200 kg)
    s, _ = fz.load_realisation(root / "tests" / "data" / "payload_affine_a68_broken_two_rate.npz")
    out, red = fz.replay(model_today, spec, s, fn)
    assert 0.6 < float(fz.OBJECTIVES["payload"].exact(red)) < 0.8


def test_cli_lists_every_objective():
    """studies.falsify names its objectives without importing JAX (fast --help): the list
    must be the library's."""
    from studies import falsify as cli

    assert set(cli.OBJ_NAMES) == set(fz.OBJECTIVES)
    from studies.summary import OBJECTIVE_TEXT  # and every one has its line in the reports' tables

    assert set(OBJECTIVE_TEXT) == set(fz.OBJECTIVES)


def test_falsify_verdict_tells_a_broken_premise_from_an_exceeded_bound():
    """A search that breaks a premise voids the claim but exceeds no bound: the page must say
    which happened (session 24: every premise hit read "Guarantee FALSIFIED" before)."""
    from studies.falsify_report import bound_objectives, falsify_verdict

    assert bound_objectives() == {"containment", "eta", "cost", "tube"}

    bounds = dict(containment=1e-10, eta=0.34, cost=0.012, tube=0.23)

    def entry(objective, falsified_runs):
        return dict(objective=objective, method="gradient", runs=2, falsified_runs=falsified_runs, best=1.02,
                    unit="ratio", random_best_10000=None, best_all_objectives=bounds)

    v = falsify_verdict({"results": [entry("premise_depth", 2), entry("tube", 0)]})
    assert v.headline.startswith("Guarantee NOT CLAIMED") and "premise_depth by gradient in 2 of 2" in v.headline
    assert v.status == "unclaimed" and any("eta ratio 0.34" in d and "tube ratio" in d for d in v.details)
    v = falsify_verdict({"results": [entry("premise_depth", 1), entry("containment", 1)]})
    assert v.headline.startswith("Guarantee FALSIFIED: containment")
    assert "a premise broke too: premise_depth" in v.headline
    assert v.status == "violated"
    just_past = dict(entry("premise_accel", 1), best=1.00028)  # a break just past 1 must not read as 1
    assert any("(1.00028)" in d for d in falsify_verdict({"results": [just_past]}).details)
    v = falsify_verdict({"results": [entry("premise_depth", 0), entry("eta", 0)]})
    assert v.status == "held" and v.headline.startswith("Not falsified")
