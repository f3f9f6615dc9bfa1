"""Tune K_p, K_v, P and R by gradient descent through the closed loop, then validate.

    python -m studies.tune [--train-samples 16] [--iters 60] [--seed 0]
        [--optimizer adam:0.03] [--val-samples 1000] [--config FILE.toml] [--out DIR [--force]]

Writes DIR/gains.json (accepted by ``python -m studies.worst_case --gains``),
DIR/history.json and DIR/report.html. Training samples come from --seed, validation
samples from a different seed (--seed + 1000), never the training set.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time

from studies._cli import (CliError, Parser, Progress, add_out_options, checkpoint, enable_compile_cache, mark_latest,
                          output_dir, nonneg_int, positive_int, run_cli, setup_host_devices)

setup_host_devices()

import jax  # noqa: E402

OPTIMIZERS = ("adam", "sgd", "adamw", "lion")


def parse_optimizer(text):
    import optax

    name, _, lr = text.partition(":")
    if name not in OPTIMIZERS:
        raise CliError(f"unknown optimizer {name!r}; choose from {', '.join(OPTIMIZERS)} (as NAME:LR)")
    try:
        rate = float(lr) if lr else 0.05
    except ValueError:
        raise CliError(f"learning rate must be a number, got {lr!r}") from None
    if not (rate > 0 and rate < 10):
        raise CliError(f"learning rate must be in (0, 10), got {rate}")
    return getattr(optax, name)(rate), f"{name}:{rate}"


def validate(model, cfg, gains, n, seed, chunk=500, adversarial=0, budget=1000.0):
    """Worst figures of n fresh samples with these gains (a BatchRunner run), and with
    ``adversarial`` > 0 of that many realisations searched by gradient ascent on the bucket
    error from the worst of them (exjax.search, ``budget`` simulation-equivalents)."""
    import numpy as np

    from exjax import montecarlo as mc
    from exjax import simulate as sim
    from exjax.tuning import TORQUE_LIMITS  # the A49 limits the validation counts against

    m = jax.jit(sim.with_gains, static_argnums=1)(model, cfg, gains)
    runner = mc.BatchRunner(m, cfg, sim.spec_of(cfg), jax.random.key(seed), min(chunk, n), reuse=True)
    parts = [runner(s0, min(s0 + runner.padded, n)) for s0 in range(0, n, runner.padded)]
    a = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    ok = a["finite"].astype(bool)
    sel = ok if ok.any() else np.ones_like(ok)
    e = np.rad2deg(a["max_e"][sel])
    adv = None
    if adversarial:
        from exjax import search

        from studies.adversarial import searched_masks

        red, best, facts = search.adversarial_from(m, cfg, sim.spec_of(cfg), jax.random.key(seed), a, adversarial,
                                                   "bucket", budget)
        _, broken, bad = searched_masks(red, best, cfg)
        adv = dict(k=facts["k"], sims_used=facts["sims_used"],
                   peak_1ms_deg=np.rad2deg(red["peak_e_sub"].max(0)).tolist(),
                   violations=int(red["containment_violations"].sum() + red["cost_violations"].sum()
                                  + red["eta_violations"].sum()
                                  + (red["max_tube_ratio"].max(axis=(-2, -1)) > 1 + 1e-9).sum()),
                   failed=int((~red["finite"].astype(bool)).sum()), premises_broken=int(broken.sum()),
                   samples_with_a_bound_broken=int(bad.sum()))
    return dict(samples=n, adversarial=adv, peak_1ms_deg=np.rad2deg(a["peak_e_sub"][sel].max(0)).tolist(),
                failed=int((~ok).sum()), max_deg=e.max(0).tolist(), p99_deg=np.percentile(e, 99, 0).tolist(),
                dig_max_cm=float(100 * a["max_tip_err"][sel].max()),
                peak_torque_kNm=(a["peak_tau"][sel].max(0) / 1e3).tolist(),
                peak_torque_commanded_kNm=(a["peak_tau_cmd"][sel].max(0) / 1e3).tolist(),
                samples_over_limit=(a["peak_tau_cmd"][sel] > np.asarray(TORQUE_LIMITS)).sum(0).tolist(),
                # the premise the loop checks: the command within the config's limit + stated excess
                samples_torque_premise_broken=(a["torque_excess_periods"][sel] > 0).sum(0).tolist(),
                containment_violations=int(a["containment_violations"].sum()),
                cost_violations=int(a["cost_violations"].sum()), eta_violations=int(a["eta_violations"].sum()),
                mismatch_violations=int(a["mismatch_violations"].sum()),
                bound_deg=np.rad2deg(np.nanmax(a["track_bound"][sel], 0)).tolist())


def main(argv=None):
    ap = Parser(prog="python -m studies.tune", description=__doc__.splitlines()[0]
                + " The defaults take about 7 minutes on a 2-core CPU (docs/findings.md, Tuning).")
    ap.add_argument("--train-samples", type=positive_int, default=16, help="samples in the training batch")
    ap.add_argument("--iters", type=positive_int, default=60, help="optimiser iterations")
    ap.add_argument("--seed", type=int, default=0, help="seed of the training samples (validation: seed + 1000)")
    ap.add_argument("--optimizer", default="adam:0.03", help="optax optimizer NAME:LR (adam, sgd, adamw, lion)")
    ap.add_argument("--val-samples", type=positive_int, default=1000, help="fresh validation samples per gain set")
    ap.add_argument("--config", type=pathlib.Path, default=None, help="TOML of exjax.Config keys (default two-rate)")
    ap.add_argument("--adversarial", type=nonneg_int, default=4,
                    help="realisations searched on the bucket error from the worst validation samples (0: none)")
    ap.add_argument("--adversarial-budget", type=float, default=1000.0, help="simulation-equivalents for that search")
    add_out_options(ap, "tune")
    args = ap.parse_args(argv)
    if not 0 < args.adversarial_budget < float("inf"):
        raise CliError(f"--adversarial-budget must be a finite positive number, got {args.adversarial_budget}")
    output_dir(args, "tune", f"{args.config.stem if args.config else 'two_rate'}-s{args.seed}")
    optimizer, opt_name = parse_optimizer(args.optimizer)
    jax.config.update("jax_enable_x64", True)
    enable_compile_cache()
    import jax.numpy as jnp
    import numpy as np
    import optax

    from exjax import montecarlo as mc
    from exjax import simulate as sim
    from exjax import tuning as tu
    from exjax.config import TWO_RATE
    from studies._cli import load_config

    cfg = load_config(args.config, base=None if args.config else TWO_RATE)
    if cfg.controller == "pd":
        raise CliError("tuning needs the set estimator: controller must be 'paper' or 'ctc'")
    t0 = time.perf_counter()
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), remat=True)
    train_key = jax.random.key(args.seed)
    batch = jax.vmap(lambda i: mc.sample_one(model, cfg, train_key, i))(jnp.arange(args.train_samples))
    params = tu.params_from_gains(model.ctrl.gains)
    step, init = tu.make_step(model, cfg, spec, optimizer)
    opt_state = init(params)
    history = []
    best = (np.inf, params)
    progress = Progress(args.iters, "tune", unit="iteration", every=10.0)
    for it in range(args.iters):
        t1 = time.perf_counter()
        new, opt_state, terms, grads = step(params, opt_state, batch)
        gnorm = optax.tree.norm(grads)
        terms = {k: float(v) for k, v in terms.items()}
        finite = all(np.isfinite(list(terms.values()))) and np.isfinite(float(gnorm))
        history.append(dict(iter=it, grad_norm=float(gnorm), seconds=time.perf_counter() - t1, **terms))
        progress.update(1, f"loss {terms['loss']:.4g} |grad| {float(gnorm):.3g}")
        checkpoint()  # a Ctrl-C whose KeyboardInterrupt was lost (_signals._on_interrupt)
        if not finite:
            print("[tune] non-finite loss or gradient: stopping, keeping the best gains so far", file=sys.stderr)
            break
        if terms["loss"] < best[0]:
            best = (terms["loss"], params)  # the loss reported is that of `params`, before the update
        params = new
    progress.close()
    train_s = time.perf_counter() - t0
    tuned = tu.gains_from_params(best[1])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "gains.json").write_text(json.dumps(dict(gains=tu.gains_to_json(tuned), structure=cfg.structure,
                                                         n_sub=cfg.n_sub, trained_on_seed=args.seed), indent=1))
    (args.out / "history.json").write_text(json.dumps(history, indent=1))
    from exjax.control import paper_gains

    val_seed = args.seed + 1000
    rows = {}
    for name, g in (("paper gains (Kp=I, Kv=1.2I)", paper_gains()), ("start (config) gains", model.ctrl.gains),
                    ("tuned gains", tuned)):
        rows[name] = validate(model, cfg, g, args.val_samples, val_seed,
                              adversarial=args.adversarial if name != "paper gains (Kp=I, Kv=1.2I)" else 0,
                              budget=args.adversarial_budget)
        print(f"[tune] validation {name}: max {np.round(rows[name]['max_deg'], 3)} deg", file=sys.stderr, flush=True)
    from exjax.montecarlo import scenario_epsilon

    from exjax import provenance

    summary = dict(provenance=provenance.collect("studies.tune", argv, args.config, args.seed),
                   config=dataclasses.asdict(cfg), train_samples=args.train_samples, iters=args.iters,
                   optimizer=opt_name, seed=args.seed, validation_seed=val_seed, train_s=train_s, validation=rows,
                   epsilon_beta_1e3=scenario_epsilon(args.val_samples, 1e-3),
                   start=tu.gains_to_json(model.ctrl.gains), tuned=tu.gains_to_json(tuned))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    write_report(args.out, summary, history)
    mark_latest(args.out, "tune")
    print(f"[tune] wrote {args.out / 'gains.json'} and {args.out / 'report.html'} ({train_s:.0f} s training)")
    return 0


def write_report(out, summary, history):
    import matplotlib.pyplot as plt

    from exjax.report import fig_to_img, page, table

    fig, axs = plt.subplots(1, 2, figsize=(10, 3))
    axs[0].plot([h["loss"] for h in history]), axs[0].set_title("objective"), axs[0].set_xlabel("iteration")
    axs[0].set_ylabel("training loss [-]")
    axs[1].semilogy([h["grad_norm"] for h in history]), axs[1].set_title("gradient norm")
    axs[1].set_xlabel("iteration"), axs[1].set_ylabel("|gradient| [-]")
    fig.tight_layout()
    g_rows = [[k, ", ".join(f"{v:.4g}" for v in summary["start"][k]),
               ", ".join(f"{v:.4g}" for v in summary["tuned"][k])]
              for k in summary["start"]]
    v_rows = []
    for name, r in summary["validation"].items():
        v_rows.append([name, *(f"{x:.3g}" for x in r["max_deg"]), *(f"{x:.3g}" for x in r["p99_deg"]),
                       f"{r['dig_max_cm']:.3g}", ", ".join(f"{x:.0f}" for x in r["peak_torque_kNm"]),
                       ", ".join(f"{x:.0f}" for x in r.get("peak_torque_commanded_kNm", [])) or "-",
                       ", ".join(str(x) for x in r.get("samples_over_limit", [])) or "-", r["containment_violations"],
                       r["cost_violations"], r["eta_violations"], r.get("mismatch_violations", "-"), r["failed"],
                       (f'{r["adversarial"]["peak_1ms_deg"][2]:.3g} ({r["adversarial"]["violations"]} viol.)'
                        if r.get("adversarial") else "-")])
    head = ["gains", "max boom", "max stick", "max bucket", "p99 boom", "p99 stick", "p99 bucket", "dig max [cm]",
            "peak delivered torque [kN m]", "peak commanded torque [kN m] (A49 limits 600, 415, 200)",
            "samples with the command over a limit", "containment viol.", "cost viol.", "eta viol.", "|a - qdd| > M",
            "failed", "adversarial: bucket peak at 1 ms [deg]"]
    sections = [("Training", f"<p>{summary['train_samples']} training samples (seed {summary['seed']}), "
                             f"{summary['iters']} iterations of {summary['optimizer']}, {summary['train_s']:.0f} s.</p>"
                 + fig_to_img(fig)),
                ("Gains before and after", table(g_rows, ["", "start", "tuned"])),
                ("Validation on fresh samples", f"<p>Seed {summary['validation_seed']}, never used in training; "
                 f"errors in degrees; eps at beta = 1e-3: {summary['epsilon_beta_1e3']:.3g}.</p>"
                 + table(v_rows, head))]
    (out / "report.html").write_text(page("exjax gain tuning", sections, verdict=tune_verdict(summary),
                                          provenance=summary.get("provenance"), config=summary.get("config")))


def tune_verdict(summary):
    """The tuning page's verdict: the tuned gains on fresh samples, guarantee and accuracy."""
    from exjax.report import GUARANTEE_MEANING, Verdict, paper_accuracy

    r = summary["validation"]["tuned gains"]
    n_viol = r["containment_violations"] + r["cost_violations"] + r["eta_violations"] + r.get("mismatch_violations", 0)
    adv = r.get("adversarial") or {}
    n_viol += adv.get("violations", 0) + adv.get("failed", 0)
    worst = dict(zip(("boom", "stick", "bucket"), r["max_deg"]))
    n_sat = max(r.get("samples_torque_premise_broken", [0])) + adv.get("premises_broken", 0)
    if r["failed"] or n_viol:
        status, head = "violated", (f"Tuned gains: guarantee NOT held on {r['samples']} fresh samples "
                                    f"({n_viol} violated checks, {r['failed']} failed samples)")
    elif n_sat:
        status, head = "unclaimed", (f"Tuned gains: no violation on {r['samples']} fresh samples, but a premise of "
                                     f"Omega_eta broke in up to {n_sat} of them or of the searched realisations (the "
                                     "torque command past limit + stated excess, or a searched premise): guarantee "
                                     "not claimed")
    else:
        status, head = "held", f"Tuned gains: no violation on {r['samples']} fresh validation samples"
    start = summary["validation"].get("start (config) gains")
    details = [paper_accuracy(worst, r["dig_max_cm"], "tuned gains, worst of the validation samples")]
    if r.get("adversarial"):
        adv = r["adversarial"]
        details.append(f"Adversarial search from the {adv['k']} worst validation samples ({adv['sims_used']:.0f} "
                       f"simulation-equivalents): peak error at 1 ms "
                       + " / ".join(f"{v:.3g}" for v in adv["peak_1ms_deg"])
                       + " deg (random: " + " / ".join(f"{v:.3g}" for v in r["peak_1ms_deg"])
                       + f" deg), {adv['violations']} violated checks, {adv['failed']} failed.")
    if start:
        details.append("Against the start gains: max |e| " + " / ".join(f"{a:.3g} -> {b:.3g}" for a, b in
                                                                         zip(start["max_deg"], r["max_deg"]))
                       + f" deg, digging {start['dig_max_cm']:.3g} -> {r['dig_max_cm']:.3g} cm.")
    details.append("Validation checks containment, cost and eta at every control step and |a - qdd| <= M at "
                   "every substep; python -m studies.worst_case --gains DIR/gains.json checks every premise.")
    return Verdict(head, status, details, [], GUARANTEE_MEANING)


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
