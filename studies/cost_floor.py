"""How high can the realised cost over its guaranteed bound be for any sound set? The cost's
floor (docs/estimator.md, "The cost's floor") with the disturbance class a bound fixed
before the samples run must have: at every 1 ms instant an interval holding every sample's
eta there.

    python -m studies.cost_floor [--config FILE.toml] [--samples 1000] [--seed 53]
        [--chunk 100] [--out DIR [--force]]

Writes DIR/cost_floor.json and DIR/cost_floor.npz (the per-instant envelope of eta and the
floor per step). About 2 minutes on 2 CPU cores at the defaults.

The same envelope also answers the question for the e_dot half-width ratio (summary.json
``estimator_floor``): the information sets are re-run (``exjax.estimator.replay``) on each
sample's own measurements and applied delta_a with Omega_eta the envelope, per substep, per
period, and per period symmetric at 1 to 6 times its width, beside the sets the loop ran.
Whether the true state stayed in the re-run sets is checked (``lost_steps``).

Any prediction set of the paper's form sound for these samples holds, for each, a point plus
R = {int b u : |u(s)| <= (max_n eta_n(s) - min_n eta_n(s)) / 2}, so its cost bound is at least
max_{r in R} r' P r + r_w delta_a^2 (the same proof as monitor.cost_floor). The envelope over N
samples lies inside the envelope over all admissible ones, so the floor computed here is a
lower bound of the floor any a-priori interval class must pay; its realised-over-floor median
bounds from above the median realised / bound any such set can reach.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import pathlib
import sys
import time

import jax

from studies._cli import JOINTS, CliError, Parser, add_out_options, load_config, mark_latest, output_dir, run_cli

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exjax import control as ctl  # noqa: E402
from exjax import estimator as est  # noqa: E402
from exjax import monitor as mon  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import sets  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.loop import ROUND_OUT, _feedback  # noqa: E402
from exjax.monitor import cost_floor  # noqa: E402
from studies.summary import edot_ratio  # noqa: E402


def parse(argv):
    from studies._cli import positive_int

    p = Parser(prog="python -m studies.cost_floor", description=__doc__.split("\n\n")[0],
               epilog="Run time here at the defaults: about 2 minutes.")
    p.add_argument("--config", type=pathlib.Path, default=None,
                   help="TOML config; default: the two-rate configuration (exjax.config.TWO_RATE), as worst_case")
    p.add_argument("--samples", type=positive_int, default=1000, help="random samples")
    p.add_argument("--seed", type=int, default=53, help="seed of the random samples")
    p.add_argument("--chunk", type=positive_int, default=100, help="samples per compiled batch")
    add_out_options(p, "cost_floor")
    return p.parse_args(argv)


def floors(b_dt, p, r, half, da):
    """(N, K, 3) floor of each sample's step: the reach of the class of half-width ``half``
    (K, n_sub, 3) plus r delta_a^2 (``da`` (N, K, 3))."""
    f0 = jax.vmap(lambda h: cost_floor(b_dt, p, 2 * h, jnp.zeros(3), r))(jnp.asarray(half))  # (K, 3)
    return np.asarray(f0)[None] + np.asarray(r)[None, None] * np.asarray(da) ** 2


def tube_floor(kp, kv, dt, half, e0, v0):
    """(T + 1, 3) the least half-width, at every substep, of the reach of the design model (8)
    from the initial box |e| <= e0, |e_dot| <= v0 driven by eta with |eta - c(s)| <= half(s)
    (half (T, 3), held over each substep): |Phi_00(t)| e0 + |Phi_01(t)| v0 + sum |g_e| half.
    Any a-priori tube on |e| of that form holds it (the reach is symmetric about its centre);
    with delta_a as a further bounded input it is wider still."""
    import scipy.linalg

    n = half.shape[0]
    out = np.zeros((n + 1, 3))
    for j in range(3):
        a = np.array([[0.0, 1.0], [-kp[j], -kv[j]]])
        step, mid = scipy.linalg.expm(a * dt), scipy.linalg.expm(a * dt / 2)
        phi, taps, x = np.eye(2), np.zeros(n), mid[:, 1]
        init = np.zeros(n + 1)
        for i in range(n + 1):
            init[i] = abs(phi[0, 0]) * e0 + abs(phi[0, 1]) * v0
            phi = step @ phi
            if i < n:
                taps[i] = abs(x[0]) * dt  # eta held over the substep ending (i + 1/2) dt before
                x = step @ x
        out[1:, j] = np.convolve(half[:, j], taps)[:n]
        out[:, j] += init
    return out


def interval_supports(tmpl: sets.Template, b_dt, lo, hi):
    """(K, 3, M) supports of B_d {eta : lo_i <= eta <= hi_i on substep i} per period, eta's
    interval on each substep [lo, hi] (K, n_sub, 3) and b_dt (3, n_sub, 2) the design model's
    response at the substeps' midpoints times the substep: sum_i max(lo_i n.b_i, hi_i n.b_i),
    with the loop's rounding (``eta_period.input_response_sums``)."""
    proj = np.einsum("jqa,ma->jqm", np.asarray(b_dt), np.asarray(tmpl.normals))[None]  # (1, 3, Q, M)
    lo_t, hi_t = (np.moveaxis(np.asarray(x), 1, 2)[..., None] for x in (lo, hi))  # (K, 3, Q, 1)
    return (np.maximum(proj * lo_t, proj * hi_t).sum(axis=2)
            + 1e-3 * (np.abs(proj) * np.maximum(np.abs(lo_t), np.abs(hi_t))).sum(axis=2) + 1e-15)


def substep_intervals(lo, hi):
    """(K, n_sub, 3) eta's interval over each substep from its values at the instants
    (K, n_sub, 3): the envelope of the substep's two ends (it covers eta linear in between;
    whether it holds the true eta is checked by the replay's containment)."""
    flat_lo, flat_hi = (np.asarray(x).reshape(-1, 3) for x in (lo, hi))
    nxt_lo = np.concatenate([flat_lo[1:], flat_lo[-1:]])
    nxt_hi = np.concatenate([flat_hi[1:], flat_hi[-1:]])
    return np.minimum(flat_lo, nxt_lo).reshape(lo.shape), np.maximum(flat_hi, nxt_hi).reshape(hi.shape)


REC_KEYS = ("q_des", "q_meas", "delta_a", "e", "e_dot", "x_hat", "rate_interval")


@functools.partial(jax.jit, static_argnums=1)
def _replay_batch(model, spec, tmpl, w, *rec):
    """``estimator_floor`` on one batch: one program per spec and batch shape, w an argument
    (each Omega_eta class reuses it)."""
    p, g = ctl.p_blocks(model.ctrl.gains), model.ctrl.gains
    noise = model.ctrl.noise
    k_idx = jnp.arange(rec[0].shape[1])

    def one(q_des, q_meas, da, e, e_dot, x_hat, rate):
        e_meas = q_des - q_meas
        lo, hi = e_meas - noise - ROUND_OUT, e_meas + noise + ROUND_OUT
        c0 = jax.vmap(lambda xh, k: _feedback(model, spec, est.Posterior(None, None, xh, None, None), k)[1])(
            x_hat, k_idx)
        r = est.replay(tmpl, model.est.init_support, model.est.phi, model.est.gam, w, lo, hi, da, c0, rate)
        h_pred = jnp.concatenate([model.est.init_support[None], r.h_next[:-1]])
        x_true = jnp.stack([e, e_dot], axis=-1)
        contained, _ = jax.vmap(mon.containment, (None, 0, 0, 0, 0, None, None))(tmpl, h_pred, x_true, lo, hi, noise,
                                                                               spec.containment_tol)
        verts = jax.vmap(jax.vmap(sets.vertices, (None, 0)), (None, 0))(tmpl, r.h_cost)  # (K, 3, M, 2)
        bound = jnp.max(jnp.einsum("kjma,jab,kjmb->kjm", verts, p, verts), axis=-1) + g.r * da**2
        return contained, r.post.edot_halfwidth, bound

    return jax.vmap(one)(*rec)


def estimator_floor(model, spec, tmpl, w, rec):
    """The information sets re-run (``estimator.replay``) on every sample's own measurements
    and applied delta_a with B_d Omega_eta's supports ``w`` (K, 3, M), and the loop's own e_dot
    cuts (A61): (contained (N, K, 3), e_dot half-width (N, K, 3), cost bound (N, K, 3) at the
    applied delta_a). rec: the loop's per-step outputs (``REC_KEYS``), each (N, K, ...)."""
    n = rec["q_des"].shape[0]
    parts = [_replay_batch(model, spec, tmpl, jnp.asarray(w), *(jnp.asarray(rec[k][s0:s0 + 500]) for k in REC_KEYS))
             for s0 in range(0, n, 500)]
    return tuple(np.concatenate([np.asarray(x[i]) for x in parts]) for i in range(3))


def main(argv=None):
    from exjax.config import TWO_RATE

    args = parse(argv)
    cfg = load_config(args.config, base=None if args.config else TWO_RATE)
    if cfg.controller == "pd":
        raise CliError("the pd controller has no information sets and no cost bound")
    if cfg.sample_slabs:
        raise CliError("sample_slabs (A62) is not replayed by the estimator floor: run it with sample_slabs = false")
    out_dir = output_dir(args, "cost_floor",
                         f"{args.config.stem if args.config else 'two_rate'}-n{args.samples}-s{args.seed}")
    t0 = time.perf_counter()
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), diagnostics=True)
    key = jax.random.key(args.seed)
    f = jax.jit(jax.vmap(lambda s: sim.rollout(model, s, spec)))
    hi = lo = None
    marks, envelopes = {100, 200, 500, 1000, 2000, 5000, 10000}, {}  # the envelope after the first N samples
    keep = {k: [] for k in ("cost", "cost_bound", "cost_floor", "delta_a", "finite", "e_peak", "q_des", "q_meas", "e",
                            "e_dot", "x_hat", "edot_halfwidth", "eta_halfwidth", "rate_interval")}
    for s0 in range(0, args.samples, args.chunk):
        idx = jnp.arange(s0, min(s0 + args.chunk, args.samples))
        out = f(jax.vmap(lambda i: mc.sample_one(model, cfg, key, i, spec))(idx))
        ok = np.asarray(jnp.all(out.finite, axis=-1))
        eta = np.asarray(out.eta_sub)[ok]  # (B, K, n_sub, 3)
        if eta.shape[0]:
            hi = eta.max(axis=0) if hi is None else np.maximum(hi, eta.max(axis=0))
            lo = eta.min(axis=0) if lo is None else np.minimum(lo, eta.min(axis=0))
        n_done = int(idx[-1]) + 1
        if hi is not None and (n_done in marks or n_done == args.samples):
            envelopes[n_done] = 0.5 * (hi - lo)
        for k in keep:
            keep[k].append(np.asarray(getattr(out, k)))
        print(f"[cost_floor] {int(idx[-1]) + 1}/{args.samples} samples, {int((~ok).sum())} failed in this batch",
              file=sys.stderr, flush=True)
    a = {k: np.concatenate(v) for k, v in keep.items()}
    ok = a["finite"].all(axis=-1)
    failed = int((~ok).sum())
    if not ok.any():
        raise CliError(f"all {args.samples} samples failed numerically: no floor to compute")
    g = model.ctrl.gains
    b_dt = ctl.design_model(g.kp, g.kv, spec.ts, spec.two_rate, n_quad=spec.n_sub)[2] * (spec.ts / spec.n_sub)
    p = ctl.p_blocks(g)
    half = 0.5 * (hi - lo)  # (K, n_sub, 3): the least interval holding every finite sample's eta
    da = a["delta_a"][ok]
    floor = floors(b_dt, p, g.r, half, da)
    cost, bound, oracle = a["cost"][ok], a["cost_bound"][ok], a["cost_floor"][ok]
    # the same reach with our own Omega_eta's half-width (per period, held over its substeps):
    # what the disturbance part of our bound costs, against the posterior set's part
    ours = 0.5 * (np.asarray(model.bounds.eta_hi) - np.asarray(model.bounds.eta_lo))[: half.shape[0], None, :]
    floor_ours = floors(b_dt, p, g.r, np.broadcast_to(ours, half.shape), da)

    def med(x):  # each sample's median over steps and joints, then the median over samples
        return float(np.median(np.nanmedian(x, axis=(1, 2))))

    def med_joint(x):
        return {j: float(np.median(np.nanmedian(x[..., i], axis=1))) for i, j in enumerate(JOINTS)}

    # the a-priori tube's floor (design model, the same envelope) against the worst |e| of these samples
    dt = spec.ts / spec.n_sub
    tf = tube_floor(np.asarray(g.kp), np.asarray(g.kv), dt, half.reshape(-1, 3), np.deg2rad(cfg.init_e_deg),
                    np.deg2rad(cfg.init_edot_deg))
    worst_e = a["e_peak"][ok].max(axis=(0, 1))  # every 1 ms state
    tube = np.asarray(model.bounds.tube_e)
    tube_max = tube.max(axis=0) if np.all(np.isfinite(tube)) and tube.max() > 0 else None
    tube_facts = dict(
        floor_max_deg=dict(zip(JOINTS, np.rad2deg(tf.max(axis=0)).tolist())),
        worst_e_deg=dict(zip(JOINTS, np.rad2deg(worst_e).tolist())),
        floor_over_worst=dict(zip(JOINTS, (tf.max(axis=0) / worst_e).tolist())),
        ours_max_deg=dict(zip(JOINTS, np.rad2deg(tube_max).tolist())) if tube_max is not None else None,
        ours_over_floor=dict(zip(JOINTS, (tube_max / tf.max(axis=0)).tolist())) if tube_max is not None else None,
        meaning="floor: the least a-priori bound on |e| over the dig that a tube of the design model's form (8) "
                "with an interval eta class holding every one of these samples' eta can give (with delta_a taken "
                "as a further bounded input, as exjax.tube does, it is wider still); over the worst |e| of these "
                "samples: the a-priori ratio such a tube could reach at best against random samples")
    # the estimator's floor: the information sets re-run on the same measurements and delta_a
    # with Omega_eta the envelope of these samples' eta, per substep and per period
    tmpl = sets.Template(model.est.normals, model.est.vertex_maps)
    rec = {k: a[k][ok] for k in REC_KEYS}
    s_lo, s_hi = substep_intervals(lo, hi)
    sym = np.broadcast_to(np.maximum(-s_lo, s_hi).max(axis=1, keepdims=True), s_lo.shape)  # (K, n_sub, 3)
    classes = dict(per_substep=(s_lo, s_hi),
                   per_period=(np.broadcast_to(s_lo.min(axis=1, keepdims=True), s_lo.shape),
                               np.broadcast_to(s_hi.max(axis=1, keepdims=True), s_hi.shape)),
                   **{f"per_period_symmetric_x{x:g}": (-x * sym, x * sym) for x in (1, 2, 3, 4, 6)})
    est_facts = dict(ours=dict(edot_halfwidth_ratio=edot_ratio(a["edot_halfwidth"][ok].max(axis=0),
                                                               np.abs(rec["e_dot"]).max(axis=0)),
                               median_realised_over_bound=med(cost / bound)))
    for name, (c_lo, c_hi) in classes.items():
        contained, hw, bnd = estimator_floor(model, spec, tmpl, interval_supports(tmpl, b_dt, c_lo, c_hi), rec)
        est_facts[name] = dict(edot_halfwidth_ratio=edot_ratio(hw.max(axis=0), np.abs(rec["e_dot"]).max(axis=0)),
                               median_realised_over_bound=med(cost / bnd),
                               lost_steps=int((~contained).sum()), sample_steps=int(contained.size),
                               edot_halfwidth_median_deg_s=dict(zip(JOINTS, np.rad2deg(
                                   np.median(hw[:, 1:], axis=(0, 1))).tolist())))
    est_facts["ours"]["edot_halfwidth_median_deg_s"] = dict(zip(JOINTS, np.rad2deg(
        np.median(a["edot_halfwidth"][ok][:, 1:], axis=(0, 1))).tolist()))
    # our sets' Omega_eta (the period's, A60) against that envelope, period by period
    over_env = a["eta_halfwidth"][ok].max(axis=0) / sym[:, 0]
    est_facts["ours"]["omega_eta_over_symmetric_envelope"] = dict(
        median=dict(zip(JOINTS, np.median(over_env, axis=0).tolist())),
        max=dict(zip(JOINTS, over_env.max(axis=0).tolist())))
    est_facts["meaning"] = (
        "the information sets re-run (exjax.estimator.replay) on each sample's own measurements and applied delta_a "
        "with Omega_eta the envelope of these samples' eta: per_substep an interval on every 1 ms substep (the "
        "envelope of its two ends), per_period one interval per control period (the form of the structured method); "
        "per_period_symmetric_xS: [-S m_k, S m_k], m_k the period's largest |eta| of any sample (the form of our "
        "bounds, S times the least); ours: the sets the loop ran, omega_eta_over_symmetric_envelope their "
        "Omega_eta's half-width (the largest of any sample, per period) over m_k. edot_halfwidth_ratio as "
        "summary.json's tightness; lost_steps: steps where the "
        "true state left the re-run set (a check that can fail: the envelope is read at the 1 ms instants only); "
        "delta_a and the trajectories are the loop's own, so this is what the estimator alone would give")
    below = int((bound < floor * (1 - 1e-3) - 1e-15).sum())
    below_ours = int((bound < floor_ours * (1 - 1e-3) - 1e-15).sum())
    summary = dict(
        config=str(args.config) if args.config else "exjax.config.TWO_RATE", samples=args.samples, seed=args.seed,
        failed_samples=failed,
        median_realised_over_bound=med(cost / bound),
        median_realised_over_floor_apriori=med(cost / floor),
        median_realised_over_floor_apriori_per_joint=med_joint(cost / floor),
        median_bound_over_floor_apriori=med(bound / floor),
        median_realised_over_floor_oracle=med(cost / oracle),
        median_realised_over_floor_by_envelope_samples={
            str(n): med(cost / floors(b_dt, p, g.r, h, da)) for n, h in sorted(envelopes.items())},
        median_ours_reach_over_floor_apriori=med(floor_ours / floor),
        median_bound_over_ours_reach=med(bound / floor_ours),
        share_of_sample_steps_above_0_1=float(np.mean(cost / floor >= 0.1)),
        bound_below_floor_steps=below,
        bound_below_ours_reach_steps=below_ours,
        apriori_tube=tube_facts,
        estimator_floor=est_facts,
        eta_halfwidth_median=dict(zip(JOINTS, np.median(half, axis=(0, 1)).tolist())),
        target="median realised / bound >= 0.1 (issue 11)",
        meaning="apriori: the floor of any set whose Omega_eta is an interval at every 1 ms instant holding every one "
                "of these samples' eta (a set fixed before the samples run must hold at least that); oracle: the "
                "per-sample floor of monitor.cost_floor (an interval holding 0 and the sample's own eta); "
                "by_envelope_samples: the a-priori floor from the envelope of the first N samples only (it widens "
                "with N, so the ratio falls); ours_reach: the same reach with our Omega_eta's half-width, so "
                "bound = (bound / ours_reach) x (ours_reach / floor) x floor splits our bound's excess into the "
                "posterior set's and template's part and Omega_eta's part. "
                "bound_below_floor_steps: steps where our bound fell below the a-priori floor (a check that can "
                "fail: our Omega_eta is such an interval while no eta leaves it)",
        wall_s=time.perf_counter() - t0)
    (out_dir / "cost_floor.json").write_text(json.dumps(summary, indent=2))
    np.savez(out_dir / "cost_floor.npz", eta_hi=hi, eta_lo=lo,
             floor_step=floors(b_dt, p, g.r, half, np.zeros((1, *cost.shape[1:])))[0])
    mark_latest(out_dir, "cost_floor")
    print(f"[cost_floor] realised / bound median {summary['median_realised_over_bound']:.3g}; realised / a-priori "
          f"floor median {summary['median_realised_over_floor_apriori']:.3g} (per joint "
          + ", ".join(f"{v:.3g}" for v in summary["median_realised_over_floor_apriori_per_joint"].values())
          + f"); bound / floor median {summary['median_bound_over_floor_apriori']:.3g} (Omega_eta's reach / floor "
          f"{summary['median_ours_reach_over_floor_apriori']:.3g}, bound / Omega_eta's reach "
          f"{summary['median_bound_over_ours_reach']:.3g}); {below} steps with the bound "
          f"below the floor; the a-priori tube's floor over the worst |e| "
          + ", ".join(f"{v:.3g}" for v in tube_facts["floor_over_worst"].values())
          + (", ours over it " + ", ".join(f"{v:.3g}" for v in tube_facts["ours_over_floor"].values())
             if tube_facts["ours_over_floor"] else "")
          + "; the estimator with the envelope as Omega_eta: e_dot ratio per substep "
          + ", ".join(f"{v:.3g}" for v in est_facts["per_substep"]["edot_halfwidth_ratio"].values())
          + ", per period " + ", ".join(f"{v:.3g}" for v in est_facts["per_period"]["edot_halfwidth_ratio"].values())
          + ", ours " + ", ".join(f"{v:.3g}" for v in est_facts["ours"]["edot_halfwidth_ratio"].values())
          + f" (realised / bound median {est_facts['per_substep']['median_realised_over_bound']:.3g}, "
          f"{est_facts['per_period']['median_realised_over_bound']:.3g}; lost steps "
          f"{est_facts['per_substep']['lost_steps']}, {est_facts['per_period']['lost_steps']})"
          + f"; {failed} failed samples; wrote {out_dir / 'cost_floor.json'} ({summary['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
