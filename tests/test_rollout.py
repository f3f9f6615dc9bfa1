"""The closed loop: batching, recompilation, soundness of the sets and of the cost bound."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_batch

from exjax import control as ctl
from exjax import simulate as sim
from exjax.config import Config, two_rate_config
from exjax.params import replace


def as_np(out):
    return sim.as_arrays(out)


@pytest.fixture(scope="module")
def two_rate():
    cfg = two_rate_config(mode="bucket")
    return sim.build_model(cfg), sim.spec_of(cfg)


@pytest.mark.slow
def test_vmap_equals_loop_of_single_rollouts(two_rate, batched_rollout):
    # The two-rate loop tracks (the literal 10 Hz loop loses the arm, and a diverging run
    # amplifies round-off differences between fused batched and single programs); even the
    # 1 ms loop through the soil amplifies them to ~1e-9 relative, hence rtol 1e-7.
    model, spec = two_rate
    batch = make_batch(model, 4, seed=1, spec=spec)  # 4: the batch program of test_two_rate_sound and others
    out = as_np(batched_rollout(model, batch, spec))
    single = jax.jit(sim.rollout, static_argnums=2)
    for i in range(4):
        s = jax.tree_util.tree_map(lambda a: a[i], batch)
        one = as_np(single(model, s, spec))
        for k in ("q", "tau", "cost_bound", "set_support", "delta_a"):
            np.testing.assert_allclose(out[k][i], one[k], rtol=1e-7, atol=1e-10, err_msg=k)


def test_rollout_outputs_and_no_recompile(model, spec, batched_rollout):
    b1 = make_batch(model, 8, seed=2)  # 8: the batch shape test_soundness_implication_literal_config reuses
    out = as_np(batched_rollout(model, b1, spec))
    n = spec.n_steps
    assert out["q"].shape == (8, n, 3) and out["tip"].shape == (8, n, 2)
    for key in ("q_des", "q_meas", "tau", "tau_load", "depth", "payload", "tip_err", "cost", "cost_bound",
                "contained", "eta_in", "delta_a", "set_support"):
        assert key in out
    size = batched_rollout._cache_size()
    b2 = make_batch(model, 8, seed=3, kc_range=(120000.0, 130000.0))  # new soil values
    batched_rollout(model, b2, spec)
    assert batched_rollout._cache_size() == size
    # the measurement noise stays inside its bound (the literal loop may diverge to NaN)
    noise = np.abs(out["q_meas"] - out["q"])
    assert np.isfinite(noise).any() and np.all(noise[np.isfinite(noise)] <= np.deg2rad(0.5) + 1e-15)
    # the soil is really cut and the bucket really fills
    assert np.nanmax(out["depth"]) > 0.3 and np.nanmax(out["payload"][:, -1]) > 300


def test_soundness_implication_literal_config(model, spec, batched_rollout):
    """Whenever every earlier disturbance was inside B_d Omega_eta, the true state is in its set
    and the realised cost is below its bound. (The literal configuration often breaks the
    premise: that is a finding reported by the studies, not hidden here.)"""
    out = as_np(batched_rollout(model, make_batch(model, 8, seed=4), spec))
    w = out["w_in"].all(axis=-1)
    premise = np.cumprod(np.concatenate([np.ones((8, 1), bool), w[:, :-1]], 1), axis=1).astype(bool)
    assert premise.sum() > 8 * 5  # non-trivial: several steps per sample satisfy it
    assert np.all(out["contained"].all(-1)[premise])
    ok = premise & w  # the state was in its set and this step's disturbance in its bound
    assert np.all((out["cost"] <= out["cost_bound"] * (1 + 1e-9) + 1e-15).all(-1)[ok])


def test_two_rate_sound_and_too_small_bound_caught(two_rate, batched_rollout):
    model, spec = two_rate
    batch = make_batch(model, 4, seed=5, spec=spec)
    out = as_np(batched_rollout(model, batch, spec))
    assert out["w_in"].all(), "disturbances left the stated Omega_eta"
    assert out["contained"].all()
    assert np.all(out["cost"] <= out["cost_bound"] * (1 + 1e-9))
    assert np.rad2deg(np.abs(out["e"]).max()) < 10.0
    # the derived method's premise held, and the observer's part stayed inside its
    # derived (l1) bound at every step: eta = m + Kp eps0 + Kv eps1
    assert out["mismatch_in"].all()
    base = np.maximum(-np.asarray(model.bounds.eta_lo_base), np.asarray(model.bounds.eta_hi_base))
    b = model.bounds
    obs_pad = (np.asarray(b.eta_hi) - np.asarray(b.eta_hi_base)) - (np.asarray(b.mismatch_bound) - base)
    assert np.all(out["observer_peak"] <= obs_pad) and np.all(obs_pad > 0)
    assert out["observer_peak"].max() > 0.1 * obs_pad.min()  # a bound of the right order, not vacuous
    # the cost's floor (monitor.cost_floor): positive, and never above our bound while eta is
    # inside Omega_eta (ours is one of the interval classes the floor covers)
    assert np.all(out["cost_floor"] > 0)
    assert np.all(out["cost_floor"] <= out["cost_bound"] * (1 + 1e-3))
    # the period's Omega_eta from the commanded |a| (A60): inside the a-priori one, tighter
    # somewhere, and eta inside it at every substep (eta_in, w_in above)
    prior = np.maximum(-np.asarray(model.bounds.eta_lo), np.asarray(model.bounds.eta_hi))[: spec.n_steps]
    assert np.all(out["eta_halfwidth"] <= prior * (1 + 1e-12)) and np.any(out["eta_halfwidth"] < 0.9 * prior)
    assert out["eta_in"].all()
    # the premise search's objective sees the stated premises: none saturates by construction
    # (the contact's |shear|, at 1 in steady cutting, sat in its max from session 14 to 17 and
    # pinned every sample's premise ratio at 1 - 5e-9), and the contact premise itself held
    assert out["premise_ratio"].max() < 0.95 and out["contact_in"].all()
    # premise_ratio is the max of each premise's own ratio (records.PREMISES), every one of
    # which the run exercised (above 0) without reaching its bound
    np.testing.assert_array_equal(out["premise_ratio"], out["premise_ratios"].max(axis=-1))
    assert np.all(out["premise_ratios"].max(axis=(0, 1)) > 0) and np.all(out["premise_ratios"] < 1)
    # the payload-error premise: per period (A54) and at the true payload m, |dm| <= c m + d
    # (A68); the ratio the monitor reports is the realised error over the smaller of the two at
    # every substep, below 1 here and never below the error over the period's premise alone
    pe = np.asarray(model.bounds.payload_error)
    assert np.all(out["payload_err_ratio"] >= out["payload_err_peak"] / pe * (1 - 1e-12))
    assert np.all(out["payload_err_ratio"] <= 1) and out["payload_err_ratio"].max() > 0
    # c = 0: the premise is min(pe_k, d) exactly (d = inf: pe_k alone), and a d below the
    # realised error breaks it; c > 0: the ratio lies between those of pe_k and min(pe_k, d)
    aff = lambda c, d: replace(model, bounds=replace(model.bounds, payload_error_affine=np.array([c, d])))
    alone = as_np(batched_rollout(aff(0.0, np.inf), batch, spec))
    np.testing.assert_allclose(alone["payload_err_ratio"], out["payload_err_peak"] / pe, rtol=1e-12)
    d = 0.5 * out["payload_err_peak"].max()
    flat = as_np(batched_rollout(aff(0.0, d), batch, spec))
    np.testing.assert_allclose(flat["payload_err_ratio"], out["payload_err_peak"] / np.minimum(pe, d), rtol=1e-12)
    assert flat["payload_err_ratio"].max() > 1.9 and (flat["premise_ratios"][..., 2] > 1).any()
    sloped = as_np(batched_rollout(aff(0.05, d), batch, spec))["payload_err_ratio"]
    assert np.all(sloped >= alone["payload_err_ratio"] * (1 - 1e-12))
    assert np.all(sloped <= flat["payload_err_ratio"] * (1 + 1e-12))
    assert (sloped < flat["payload_err_ratio"] * 0.99).any()
    # the guarantee check must catch a deliberately too-small Omega_eta (both the a-priori one
    # and the period's from the commanded |a|, A60, which the estimator uses where it is
    # tighter: everywhere here), and the monitor a too-small payload-error premise
    b = model.bounds
    small = replace(model, est=replace(model.est, w_support=model.est.w_support * 0.01),
                    bounds=replace(b, payload_error=b.payload_error * 1e-3, post_const=b.post_const * 0.01,
                                   post_gain=b.post_gain * 0.01, eta_lo=b.eta_lo * 0.01, eta_hi=b.eta_hi * 0.01,
                                   mismatch_bound=b.mismatch_bound * 0.01))
    bad = as_np(batched_rollout(small, batch, spec))
    assert (~bad["w_in"]).sum() > 0
    assert (~bad["contained"]).sum() > 0
    assert bad["payload_err_ratio"].max() > 1
    # and the floor check catches the bound of the too-small sets below what the realised eta reaches
    assert (bad["cost_floor"] > bad["cost_bound"] * (1 + 1e-3)).any()
    assert (~bad["eta_in"]).sum() > 0


def test_estimator_replay_reproduces_the_loop_and_the_floor_can_fail(two_rate, batched_rollout):
    """estimator.replay, the recursion on recorded measurements and delta_a, reproduces the
    loop's sets, e_dot half-widths and cost bounds when given the loop's own B_d Omega_eta
    (A60 off, so that the loop used the a-priori one); studies.cost_floor's interval
    supports agree with the build's (a different quadrature); and its containment check
    catches a 100x too small Omega_eta."""
    from studies import cost_floor as cf

    from exjax import sets

    model, spec = two_rate
    b = model.bounds
    plain = replace(model, bounds=replace(b, post_const=jnp.full_like(b.post_const, jnp.inf)))
    out = as_np(batched_rollout(plain, make_batch(model, 4, seed=5, spec=spec), spec))
    tmpl = sets.Template(model.est.normals, model.est.vertex_maps)
    contained, hw, bound = cf.estimator_floor(plain, spec, tmpl, np.asarray(model.est.w_support), out)
    assert contained.all()
    np.testing.assert_allclose(hw, out["edot_halfwidth"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(bound, out["cost_bound"], rtol=1e-9, atol=1e-15)
    ns = spec.n_sub
    lo = np.repeat(np.asarray(b.eta_lo)[:, None], ns, axis=1)
    hi = np.repeat(np.asarray(b.eta_hi)[:, None], ns, axis=1)
    g = model.ctrl.gains
    b_dt = np.asarray(ctl.design_model(g.kp, g.kv, spec.ts, True, n_quad=ns)[2]) * (spec.ts / ns)
    w = cf.interval_supports(tmpl, b_dt, lo, hi)
    np.testing.assert_allclose(w, np.asarray(model.est.w_support), rtol=3e-3)
    small, _, _ = cf.estimator_floor(plain, spec, tmpl, 0.01 * w, out)
    assert (~small).sum() > 0


def test_sample_slabs_keep_the_state_and_narrow_the_posterior(two_rate, batched_rollout):
    """A62 (opt-in): the prediction also cut by one slab per chosen 1 ms sample. The true state
    stays in every set, no cut comes out empty, and the posterior's e-extent (the set bound)
    falls below the measurement strip's +- N that it equals without them."""
    model, spec = two_rate
    batch = make_batch(model, 4, seed=5, spec=spec)
    base = as_np(batched_rollout(model, batch, spec))
    out = as_np(batched_rollout(model, batch, dataclasses.replace(spec, sample_slabs=True)))
    assert spec.rate_strip and out["contained"].all() and not out["empty"].any() and out["w_in"].all()
    assert np.median(out["track_bound"][:, 1:, 0]) < 0.7 * np.median(base["track_bound"][:, 1:, 0])
    assert np.median(out["edot_halfwidth"][:, 1:]) <= np.median(base["edot_halfwidth"][:, 1:])


def test_soil_shift_keeps_every_check_and_narrows_the_bucket(two_rate, batched_rollout):
    """A71 (the default since session 37): the period's Omega_eta with the soil estimate as a known
    shift. Every check holds, and against the loop without it the bucket's half-width in the cut
    falls (the probe: 11 % at the median period); the boom and the stick move by under 5 %."""
    model, spec = two_rate
    assert spec.soil_shift
    batch = make_batch(model, 4, seed=5, spec=spec)
    base = as_np(batched_rollout(model, batch, dataclasses.replace(spec, soil_shift=False)))
    out = as_np(batched_rollout(model, batch, spec))
    assert all(out[k].all() for k in ("contained", "eta_in", "w_in", "mismatch_in")) and not out["empty"].any()
    cut = np.asarray(model.ref.in_cut)[:-1].reshape(-1, spec.n_sub).any(axis=1)
    r = np.median(out["eta_halfwidth"][:, cut] / base["eta_halfwidth"][:, cut], axis=(0, 1))
    assert r[2] < 0.95 and np.all(np.abs(r[:2] - 1) < 0.05), r


def test_cost_floor_is_the_reach_of_the_half_interval_class():
    """monitor.cost_floor against an independent reference: for eta = 2h held constant, the
    point of the reach {int b u : |u| <= h} extreme in e has e = h int_0^Ts |[expm(A s) B]_e| ds
    (scipy's quad and expm, not the design model's quadrature)."""
    import jax.numpy as jnp
    import scipy.integrate
    import scipy.linalg

    from exjax import control as ctl
    from exjax.monitor import cost_floor

    kp, kv, ts, n_sub = np.array([30.0, 100.0, 400.0]), np.array([11.0, 20.0, 40.0]), 0.1, 100
    b_dt = ctl.design_model(jnp.asarray(kp), jnp.asarray(kv), ts, True, n_quad=n_sub)[2] * (ts / n_sub)
    h = np.array([2.0, 5.0, 40.0])
    da, r = jnp.array([0.3, -1.0, 2.0]), jnp.array([1e-3, 2e-3, 1e-4])
    # eta over the whole period, then over its second half only: time to go in [0, Ts/2]
    # (this one would catch the input response read forwards in time)
    for first, reach in ((0, ts), (n_sub // 2, ts / 2)):
        eta = jnp.zeros((n_sub, 3)).at[first:].set(2 * jnp.asarray(h))
        for c in (0, 1):
            p = np.zeros((3, 2, 2))
            p[:, c, c] = 1.0
            got = np.asarray(cost_floor(b_dt, jnp.asarray(p), eta, da, r))
            ref = np.array([(h[j] * scipy.integrate.quad(lambda s: abs(scipy.linalg.expm(
                np.array([[0.0, 1.0], [-kp[j], -kv[j]]]) * s)[c, 1]), 0.0, reach, limit=200)[0]) ** 2
                for j in range(3)])
            # 5e-4: the floor's 1 ms midpoint rule where b changes sign inside a substep (Kp = 400)
            np.testing.assert_allclose(got, ref + np.asarray(r * da**2), rtol=5e-4)


@pytest.mark.slow
def test_plant_step_convergence():
    """10 ms RK4 substeps against 1 ms, same controller samples (PD, no noise).

    Over the approach (first 1.5 s, free space) the two agree to well below 0.01 deg.
    Over the whole dig the literal 10 Hz loops are so far from tracking (tens of degrees)
    that small integration differences are amplified; docs/assumptions.md states both.
    """
    outs = []
    for n_sub in (10, 100):
        c = Config(mode="bucket", n_sub=n_sub, controller="pd", noise_deg=1e-9)
        m = sim.build_model(c)
        sp = sim.spec_of(c)
        outs.append(as_np(jax.jit(sim.rollout, static_argnums=2)(m, sim.nominal_sample(m, sp), sp)))
    diff = np.abs(outs[0]["q"][:15] - outs[1]["q"][:15]).max()
    assert np.isfinite(diff) and np.rad2deg(diff) < 0.01, np.rad2deg(diff)


def test_model_and_spec_must_agree(model, spec):
    """A spec whose substep grid, horizon, step, structure, controller or payload model the
    model was not built for is refused at trace time, before anything runs on misaligned plan
    indices or on a tube made for another controller (ctc's delta_a bound is 0: a paper spec on
    it would run ctc); the loop's own options pass, and the model's spec is the default."""
    from exjax.config import Controller, PayloadModel

    s = jax.tree_util.tree_map(lambda a: a[0], make_batch(model, 1, seed=0))
    assert model.spec == spec
    for bad in (dict(n_sub=spec.n_sub * 2), dict(n_steps=spec.n_steps + 1), dict(ts=0.05), dict(two_rate=True),
                dict(controller=Controller.CTC), dict(payload_model=PayloadModel.SPEED)):
        with pytest.raises(ValueError, match="spec"):
            jax.eval_shape(lambda m, x: sim.rollout(m, x, dataclasses.replace(spec, **bad)), model, s)
    for fine in (dict(), dict(diagnostics=True, n_steps=2, plant_steps=2)):
        jax.eval_shape(lambda m, x: sim.rollout(m, x, dataclasses.replace(spec, **fine)), model, s)
    assert jax.eval_shape(lambda m, x: sim.rollout(m, x), model, s).e.shape == (spec.n_steps, 3)


def test_soil_ff_plan_changes_only_the_cut_and_stays_sound(two_rate, batched_rollout):
    """soil_ff = plan is wired through the loop: the same torques as the paper's form until
    the teeth reach the soil, others in it, and the sets stay sound (the structured soil
    bound allows the estimate any direction)."""
    from exjax.config import SoilFeedforward

    model, spec = two_rate
    batch = make_batch(model, 4, seed=5, spec=spec)  # test_two_rate_sound's: its program is reused
    paper = as_np(batched_rollout(model, batch, spec))
    plan = as_np(batched_rollout(model, batch, dataclasses.replace(spec, soil_ff=SoilFeedforward.PLAN)))
    # in the air the smooth depth leaves a vanishing force, so the torques agree to far below 1 N m
    dry = np.all(paper["depth"] < 1e-4, axis=0) & (np.arange(spec.n_steps) < 8)
    in_soil = np.all(paper["depth"] > 0.05, axis=0)
    assert dry.any() and in_soil.any()
    assert np.max(np.abs(plan["tau"][:, dry] - paper["tau"][:, dry])) < 1.0  # N m
    assert np.max(np.abs(plan["tau"][:, in_soil] - paper["tau"][:, in_soil])) > 1e3  # N m
    assert plan["w_in"].all() and plan["contained"].all()
    assert np.all(plan["cost"] <= plan["cost_bound"] * (1 + 1e-9))


def test_torque_saturation_enforced_and_reported_as_a_broken_premise(two_rate, batched_rollout):
    """With limits the loop delivers the command clipped to them, records the command, and
    the summary counts a sample whose command passed a limit as a broken premise of
    Omega_eta (derived for the torque delivered as commanded); without limits nothing is."""
    from exjax import montecarlo as mc
    from studies.summary import broken_assumptions

    model, spec = two_rate
    batch = make_batch(model, 4, seed=5, spec=spec)  # test_two_rate_sound's: its program is reused
    free = batched_rollout(model, batch, spec)
    free_np = as_np(free)
    assert free_np["torque_in"].all()
    np.testing.assert_array_equal(free_np["tau_cmd_peak"], free_np["tau_peak"])
    lim = np.array([3.0e5, 1.5e5, 6.0e4])  # below the free run's peaks: every joint saturates
    assert np.all(free_np["tau_peak"].max(axis=(0, 1)) > lim)
    limited = replace(model, ctrl=replace(model.ctrl, torque_limit=np.asarray(lim)))
    out = batched_rollout(limited, batch, spec)
    o = as_np(out)
    assert np.all(o["tau_peak"] <= lim * (1 + 1e-12))
    sat = ~o["torque_in"]
    assert sat.any(axis=(0, 1)).all()  # every joint hit its limit somewhere
    assert np.all(o["tau_cmd_peak"][sat] > lim[np.nonzero(sat)[-1]])
    assert np.all(o["tau_cmd_peak"][~sat] <= lim[np.nonzero(~sat)[-1]])
    assert np.abs(o["q"] - free_np["q"]).max() > 1e-4  # the saturation changed the motion
    cfg = two_rate_config(mode="bucket")
    red = {k: np.asarray(v) for k, v in mc.reduce_rollout(out).items()} | dict(mass_scale=np.asarray(batch.mass_scale))
    n_sat = int(np.any(red["torque_excess_periods"] > 0, axis=-1).sum())
    assert n_sat == int(sat.any(axis=(1, 2)).sum()) > 0
    limited = dataclasses.replace(cfg, torque_limit=tuple(lim))
    assert broken_assumptions(red, limited)["samples_torque_excess_above_stated"] == n_sat
    red_free = {k: np.asarray(v) for k, v in mc.reduce_rollout(free).items()} | dict(mass_scale=red["mass_scale"])
    assert broken_assumptions(red_free, cfg)["samples_torque_excess_above_stated"] == 0
    # a stated excess (A49): Omega_eta grows by exactly (1 + margin) |D^-1| E, the same
    # saturated run keeps the premise and stays sound (eta, containment, cost checked)
    # (limits at 85 % of the free run's peaks: saturated, still tracking; lower ones lose the arm)
    lim_e = 0.85 * free_np["tau_peak"].max(axis=(0, 1))
    exc = tuple(float(v) for v in 0.5 * lim_e)
    cfg_e = dataclasses.replace(cfg, torque_limit=tuple(float(v) for v in lim_e), torque_excess_bound=exc)
    model_e = sim.build_model(cfg_e)
    grow = np.asarray(model_e.bounds.mismatch_bound) - np.asarray(model.bounds.mismatch_bound)
    np.testing.assert_allclose(grow, (1 + cfg.eta_margin) * np.einsum("kjl,l->kj", np.asarray(model.bounds.dinv_abs),
                                                                       np.asarray(exc)), rtol=1e-9)
    out_e = batched_rollout(model_e, batch, spec)
    o_e = as_np(out_e)
    assert o_e["torque_in"].all() and (o_e["tau_cmd_peak"] > lim_e).any(axis=(0, 1)).all()  # saturated, covered
    assert o_e["w_in"].all() and o_e["contained"].all() and o_e["mismatch_in"].all()
    assert np.all(o_e["cost"] <= o_e["cost_bound"] * (1 + 1e-9))
    red_e = {k: np.asarray(v) for k, v in mc.reduce_rollout(out_e).items()} | dict(mass_scale=red["mass_scale"])
    assert broken_assumptions(red_e, cfg_e)["samples_torque_excess_above_stated"] == 0


def test_paper_metrics_in_the_cut_and_zero_initial_error(two_rate, batched_rollout):
    """The paper's readings (A50): in-cut peaks never exceed the whole-run ones, the contour
    error never exceeds the same-time tip error and is a real part of it; with
    init_error_sample_scale = 0 the sampler draws x0 = 0 and leaves every other draw as it was."""
    import jax.numpy as jnp

    from exjax import montecarlo as mc

    model, spec = two_rate
    out = batched_rollout(model, make_batch(model, 4, seed=5, spec=spec), spec)  # test_two_rate_sound's program
    r = {k: np.asarray(v) for k, v in mc.reduce_rollout(out).items()}
    assert np.all(r["peak_e_cut"] <= r["peak_e_sub"]) and np.all(r["peak_e_cut"] > 0)
    assert np.all(r["peak_tip_cut"] <= r["peak_tip_sub"])
    assert np.all(r["peak_contour_cut"] <= r["peak_tip_cut"] * (1 + 1e-12))
    assert np.all(r["peak_contour_cut"] > 0.1 * r["peak_tip_cut"])  # here 0.17-0.22: the rest is lag along the path
    cut = np.asarray(model.ref.in_cut)
    assert 0.3 < cut.mean() < 0.9 and not cut[0] and not cut[-1]  # the plan starts and ends in the air
    # the in-cut peaks from the substep records and the plan's mask, aligned by hand (an
    # off-by-one in the loop's slice of in_cut would move them)
    o = as_np(out)
    n, ns = spec.n_steps, spec.n_sub
    mask = cut[: n * ns].reshape(n, ns)
    np.testing.assert_array_equal(o["e_cut_peak"],
                                  np.max(np.where(mask[None, :, :, None], np.abs(o["e_sub"]), 0.0), axis=2))
    np.testing.assert_array_equal(o["tip_cut_peak"], np.max(np.where(mask[None], o["tip_err_sub"], 0.0), axis=2))
    shifted = np.max(np.where(np.roll(mask, 1, axis=1)[None, :, :, None], np.abs(o["e_sub"]), 0.0), axis=2)
    assert np.any(shifted != o["e_cut_peak"])  # the check sees a one-substep shift
    cfg = two_rate_config(mode="bucket")
    key = jax.random.key(3)
    s1 = mc.sample_one(model, cfg, key, 7)
    s0 = mc.sample_one(model, dataclasses.replace(cfg, init_error_sample_scale=0.0), key, 7)
    assert float(jnp.abs(s1.x0).max()) > 0 and float(jnp.abs(s0.x0).max()) == 0.0
    np.testing.assert_array_equal(np.asarray(s0.kc), np.asarray(s1.kc))
    np.testing.assert_array_equal(np.asarray(s0.noise), np.asarray(s1.noise))


def test_contact_length_is_drawn_in_its_range_and_leaves_the_other_draws(model, cfg):
    """A59: each sample's elastic-contact length is log-uniform in [c / spread, c x spread],
    drawn apart from the other draws (a spread of 1 gives the same k_c, rho, noise, x0 and
    mass scale, and every sample at c); the searches' box is that range."""
    from exjax import falsify as fz
    from exjax import montecarlo as mc

    spec = sim.spec_of(cfg)
    wide = dataclasses.replace(cfg, soil_contact="elastic", contact_length_spread=2.0)
    key = jax.random.key(11)
    draw = lambda c: jax.vmap(lambda i: mc.sample_one(model, c, key, i, spec))(np.arange(400))  # noqa: E731
    a, b = draw(cfg), draw(wide)
    for f in ("kc", "rho", "noise", "x0", "mass_scale"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert np.all(np.asarray(a.contact_length) == cfg.contact_length)
    c = np.asarray(b.contact_length)
    assert c.min() >= 0.005 * (1 - 1e-12) and c.max() <= 0.02 * (1 + 1e-12)
    assert c.min() < 0.0055 and c.max() > 0.018  # the ends are reached
    frac_below = np.mean(c < 0.01)  # log-uniform: half below the nominal (binomial sd 0.025)
    assert 0.4 < frac_below < 0.6
    mid, half = fz.box(wide, model, spec)
    assert float(mid.contact_length) == pytest.approx(0.0125) and float(half.contact_length) == pytest.approx(0.0075)
    assert all(fz.inside(mid, half, jax.tree_util.tree_map(lambda x: x[i], b)) for i in range(0, 400, 57))
