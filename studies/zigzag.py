"""The bucket's zigzag, diagnosed: switch one mechanism off at a time on the worst samples.

    python -m studies.zigzag [--config FILE.toml] [--run DIR | --indices 7506 4413 7837]
        [--seed 0] [--variants ...] [--out DIR [--force]]

In the worst samples of the two-rate loop the bucket error alternates sign at every
0.1 s control step for seconds while the bucket's soil torque flips sign. This study
re-runs those samples (by seed and index: the worst bucket samples of ``--run``, a
studies.worst_case output, or ``--indices``; the default indices are the three worst of
the default run, 10^4 samples on seed 0) with one mechanism changed at a time:

- ``baseline``: the configuration as given;
- ``noise_free``: every angle-noise value zero (the inner and the outer measurement);
- ``no_delta_a``: the ctc controller (computed torque on the same sets, delta_a = 0);
- ``plant_fade``: the plant's soil force quasi-static (``soil_contact = "fade"``), fading
  below 0.3 m/s of tip speed (a force that does not flip as a relay at a reversal);
- ``comp_fade``: the controller's soil-force estimate fades below 0.3 m/s;
- ``no_soil_ff``: no soil-force estimate in the computed torque (k_c^ = 0);
- ``soil_ff_plan``: the estimate's direction from the planned tip velocity at the
  estimated pose (``soil_ff = "plan"``, A48) instead of the estimated velocity;
- ``inner_2ms``: the inner loop (observer and computed torque) at 2 ms instead of 1 ms.

Per sample and variant, over the control steps with the true tip more than 1 cm deep: the sign
changes of the bucket error, the dominant frequency of its 1 ms trace, its RMS and peak,
the sign changes of the bucket's soil torque and of the true tip velocity along the
plan's, and the peak bucket torque. A variant removes the zigzag where the bucket
error changes sign at most 3 times in the cut. Writes DIR/summary.json, DIR/traces.npz
(the 1 ms traces) and DIR/report.html. Run time: about 30 s per variant here.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

from studies._cli import CliError, Parser, add_out_options, mark_latest, output_dir, positive_int, run_cli

VARIANTS = dict(
    baseline="the configuration as given",
    noise_free="every angle-noise value zero",
    no_delta_a="delta_a = 0 (the ctc controller)",
    plant_fade="the plant's soil force quasi-static, fading below 0.3 m/s: no relay at a reversal",
    comp_fade="the controller's soil-force estimate fades below 0.3 m/s (not 0.01)",
    no_soil_ff="no soil-force estimate in the computed torque",
    soil_ff_plan="the estimate's direction from the plan's tip velocity (soil_ff = plan)",
    inner_2ms="the inner loop at 2 ms (n_sub = 50; the plant still at 1 ms)",
)
# the default run's three worst bucket samples at 1 ms (seed 0, N = 10^4, session 15)
DEFAULT_INDICES = (7506, 4413, 7837)
CUT_M = 0.01  # "in the soil": the true tip deeper than 1 cm at the control step
MAX_FLIPS = 3  # at most this many sign changes of the bucket error in the cut: no zigzag


def _same(x):
    return x


def _zero_noise(s):
    import jax.numpy as jnp

    return dataclasses.replace(s, noise=jnp.zeros_like(s.noise))


def _no_soil_ff(m):
    import jax.numpy as jnp

    return dataclasses.replace(m, ctrl=dataclasses.replace(m.ctrl, kc_nom=jnp.zeros(())))


def variant_setup(name, cfg):
    """(config, model transform, sample transform) of one variant."""
    changes = dict(no_delta_a=dict(controller="ctc"), comp_fade=dict(comp_speed_eps=0.3),
                   plant_fade=dict(soil_contact="fade", speed_eps=0.3, contact_length_spread=1.0),
                   soil_ff_plan=dict(soil_ff="plan"),
                   inner_2ms=dict(n_sub=cfg.n_sub // 2, plant_steps=2 * cfg.plant_steps)).get(name, {})
    cfg_v = dataclasses.replace(cfg, **changes).validate()
    model_fn = dict(no_soil_ff=_no_soil_ff).get(name, _same)
    sample_fn = _zero_noise if name == "noise_free" else _same
    return cfg_v, model_fn, sample_fn


def tip_velocity(arm, q, qd):
    """(T, 2) tip velocity J(q) qd at every row of q, qd (T, 3)."""
    import jax
    import numpy as np

    from exjax import kinematics as kin

    return np.asarray(jax.vmap(lambda a, b: kin.tip_jacobian(arm, a) @ b)(q, qd))


def analyse(model, spec, out):
    """Per-sample figures of one rollout (``sim.as_arrays`` with diagnostics) and its 1 ms traces."""
    import numpy as np

    ns, ts = spec.n_sub, spec.ts
    dt = ts / ns
    t_sub = np.arange(out["e_sub"].shape[0] * ns) * dt
    e = out["e_sub"][..., 2].reshape(-1)  # bucket error at every substep [rad]
    edot = out["edot_sub"].reshape(-1, 3)
    eps = out["eps_sub"].reshape(-1, 2, 3)
    q_ref, qd_ref = np.asarray(model.ref.q)[: t_sub.size], np.asarray(model.ref.qd)[: t_sub.size]
    e_all = out["e_sub"].reshape(-1, 3)
    q, qd = q_ref - e_all, qd_ref - edot
    v_true = tip_velocity(model.arm_nom, q, qd)
    v_plan = tip_velocity(model.arm_nom, q_ref, qd_ref)
    v_est = tip_velocity(model.arm_nom, q + eps[:, 0], qd + eps[:, 1])
    unit = v_plan / np.maximum(np.linalg.norm(v_plan, axis=1, keepdims=True), 1e-9)
    along_true, along_est = np.sum(v_true * unit, 1), np.sum(v_est * unit, 1)
    tl = out["tau_load_sub"][..., 2].reshape(-1)
    steps_cut = out["depth"] > CUT_M  # the smooth depth is never exactly 0
    cut = np.repeat(steps_cut, ns)  # substeps of the periods that start in the soil
    e_k = out["e"][steps_cut, 2]
    x = e[cut] - e[cut].mean() if cut.any() else np.zeros(2)
    f = np.fft.rfftfreq(x.size, dt)
    power = np.abs(np.fft.rfft(x))
    flips = lambda v: int(np.sum(np.diff(np.sign(v[np.abs(v) > 0])) != 0))  # noqa: E731
    fig = dict(
        cut_s=float(cut.sum() * dt), bucket_peak_deg=float(np.rad2deg(np.max(np.abs(e)))),
        bucket_rms_cut_deg=float(np.rad2deg(np.sqrt(np.mean(e[cut] ** 2)))) if cut.any() else 0.0,
        error_sign_changes_cut=flips(e_k), control_steps_cut=int(steps_cut.sum()),
        dominant_hz=float(f[1:][np.argmax(power[1:])]) if x.size > 2 else 0.0,
        soil_torque_sign_changes_cut=flips(tl[cut]), tip_reversals_cut=flips(along_true[cut]),
        estimated_tip_reversals_cut=flips(along_est[cut]),
        plan_tip_speed_cut_m_s=[float(np.min(np.linalg.norm(v_plan[cut], axis=1))),
                                float(np.max(np.linalg.norm(v_plan[cut], axis=1)))] if cut.any() else None,
        peak_bucket_torque_kNm=float(np.max(np.abs(out["tau_sub"][..., 2])) / 1e3))
    traces = dict(t=t_sub, e_bucket=e, tau_load_bucket=tl, tau_bucket=out["tau_sub"][..., 2].reshape(-1),
                  tip_along_true=along_true, tip_along_est=along_est, tip_along_plan=np.linalg.norm(v_plan, axis=1),
                  thd_err_bucket=eps[:, 1, 2], delta_a_bucket=np.repeat(out["delta_a"][:, 2], ns))
    return fig, traces


def parse(argv):
    ap = Parser(prog="python -m studies.zigzag", description=__doc__.splitlines()[0],
                epilog="Run time here: about 30 s per variant (the defaults: 8 variants on 3 samples, 4-5 minutes).")
    ap.add_argument("--config", type=pathlib.Path, default=None,
                    help="TOML file of exjax.Config keys; default: the two-rate configuration, as studies.worst_case")
    ap.add_argument("--run", type=pathlib.Path, default=None,
                    help="a studies.worst_case output: take its --worst worst bucket samples (its seed)")
    ap.add_argument("--worst", type=positive_int, default=3, help="how many of --run's worst samples")
    ap.add_argument("--indices", type=int, nargs="+", default=None,
                    help=f"sample indices (without --run); default: {' '.join(map(str, DEFAULT_INDICES))}, the "
                         "default run's three worst bucket samples")
    ap.add_argument("--seed", type=int, default=None, help="seed of the samples (without --run); default: 0")
    ap.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), default=list(VARIANTS), help="variants to run")
    add_out_options(ap, "zigzag")
    args = ap.parse_args(argv)
    if args.run is not None and (args.indices is not None or args.seed is not None):
        raise CliError("--run takes its seed and samples from the run: no --indices or --seed with it")
    args.indices = list(DEFAULT_INDICES) if args.indices is None else args.indices
    args.seed = 0 if args.seed is None else args.seed
    if any(i < 0 for i in args.indices):
        raise CliError(f"--indices must be non-negative sample indices, got {args.indices}")
    return args


def pick_samples(args, cfg):
    """(seed, indices, source) from --run (of the same configuration) or --indices."""
    import numpy as np

    from exjax.config import same_as_saved
    from studies import _store

    if args.run is None:
        return args.seed, [int(i) for i in args.indices], "given indices"
    try:
        s = json.loads((args.run / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CliError(f"--run {args.run}: no readable summary.json ({e})") from None
    if not same_as_saved(s.get("config"), cfg):
        raise CliError(f"--run {args.run} was run with another configuration than this study's (--config)")
    if not _store.has_samples(args.run):
        raise CliError(f"--run {args.run}: no per-sample results")
    a = _store.load_samples(args.run)
    if "seed" not in s or not {"finite", "peak_e_sub"} <= set(a):
        raise CliError(f"--run {args.run}: no seed or no per-sample 1 ms peaks (a run before them)")
    ok = np.asarray(a["finite"], bool)
    score = np.where(ok, np.asarray(a["peak_e_sub"])[:, 2], -np.inf)
    idx = [int(i) for i in np.argsort(-score)[: min(args.worst, int(ok.sum()))]]
    if not idx:
        raise CliError(f"--run {args.run}: no finite sample")
    return int(s["seed"]), idx, f"the {len(idx)} worst bucket samples of {args.run}"


def main(argv=None):
    args = parse(argv)
    from studies._cli import setup_host_devices

    setup_host_devices()
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from exjax import montecarlo as mc
    from exjax import provenance
    from exjax import simulate as sim
    from exjax.config import TWO_RATE
    from studies._cli import load_config

    cfg = load_config(args.config, None, None, base=None if args.config else TWO_RATE)
    if cfg.structure != "two_rate":
        raise CliError("the zigzag study needs the two-rate structure (the inner loop at 1 ms)")
    seed, idx, source = pick_samples(args, cfg)
    out_dir = output_dir(args, "zigzag", args.config.stem if args.config else "default")
    prov = provenance.collect("studies.zigzag", argv, args.config, seed)
    key = jax.random.key(seed)
    results, all_traces = {}, {}
    for name in args.variants:
        cfg_v, model_fn, sample_fn = variant_setup(name, cfg)
        model = model_fn(sim.build_model(cfg_v))
        spec = dataclasses.replace(sim.spec_of(cfg_v), diagnostics=True)
        fn = jax.jit(sim.rollout, static_argnums=2)
        per = {}
        for i in idx:
            s = sample_fn(mc.sample_one(model, cfg_v, key, i))
            fig, tr = analyse(model, spec, sim.as_arrays(fn(model, s, spec)))
            per[str(i)] = fig
            all_traces.update({f"{name}__{i}__{k}": v for k, v in tr.items()})
        removed = all(v["error_sign_changes_cut"] <= MAX_FLIPS for v in per.values())
        results[name] = dict(description=VARIANTS[name], samples=per, zigzag_removed=removed)
        print(f"[zigzag] {name}: " + ", ".join(f"{i}: {v['error_sign_changes_cut']}/{v['control_steps_cut']} sign "
                                              f"changes, {v['dominant_hz']:.2f} Hz, peak {v['bucket_peak_deg']:.2f} deg"
                                              for i, v in per.items())
              + (" -> removed" if removed else ""), file=sys.stderr, flush=True)
    summary = dict(provenance=prov, seed=seed, indices=idx, source=source, max_flips=MAX_FLIPS, variants=results,
                   removed_by=[n for n, r in results.items() if r["zigzag_removed"] and n != "baseline"],
                   config=json.loads(json.dumps(dataclasses.asdict(cfg))))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    np.savez(out_dir / "traces.npz", **all_traces)
    from studies.zigzag_report import write_report

    write_report(out_dir)
    mark_latest(out_dir, "zigzag")
    print(f"[zigzag] removed by: {', '.join(summary['removed_by']) or 'none'}; report: {out_dir / 'report.html'}")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
