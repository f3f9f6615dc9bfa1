"""How much of the tightness gap is the stated premises: Omega_eta, the a-priori tube and
issue 11's ratios rebuilt with stated premises set to the worst value a run realised.

    python -m studies.premise_floor RUN_DIR [--out FILE.json]

RUN_DIR: a ``studies.worst_case`` output of the structured Omega_eta (random samples, and
its searched realisations where it has them). The premises are the observer-error box
(angle and rate), |a| and the payload error, each per joint: the run's configuration is
rebuilt with one of them, and then with all of them, at the largest value realised in the
random and searched realisations, and the ratios (``summary.tightness``) are recomputed
against the same realised worst cases. A bound built this way is **not a guarantee**: its
premises were read off the samples it is held against. It is the floor of this method
with exact premises, so that the ratios split into what the premises cost and what the
method costs (the corner products, the peak-to-peak l1 bounds, the +- eta_window periods).
The depth envelope and the payload cap are kept as stated.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

from studies._cli import JOINTS, CliError, Parser, check_writable, nonneg_int, run_cli

PREMISES = ("observer_angle_bound_deg", "observer_rate_bound_deg", "accel_bound", "payload_error")


def realised_premises(parts, cfg=None) -> dict:
    """{premise: largest realised value} over the finite samples of the reductions ``parts``,
    in the config's units (deg, deg/s, rad/s^2, kg). A payload-error premise per period
    (``cfg.payload_speed_bound`` > 0, A54) is scaled, all its terms, by the largest
    realised ratio to it (``payload_speed_bound`` then joins the dict, and with an affine
    premise, A68, ``payload_error_affine``)."""
    import numpy as np

    def worst(key):
        return np.max(np.concatenate([p[key][p["finite"].astype(bool)] for p in parts]), axis=0)

    eps = np.rad2deg(worst("max_observer_err"))  # (2, 3)
    if cfg is not None and cfg.payload_speed_bound > 0 and all("max_payload_err_ratio" in p for p in parts):
        r = float(worst("max_payload_err_ratio"))
        from exjax.disturbance import bucket_cap  # every term of the premise: the stated, the capacity's, the swept
        pay = dict(payload_error=min(cfg.payload_error, bucket_cap(cfg)) * r,
                   payload_speed_bound=cfg.payload_speed_bound * r)
        if cfg.payload_error_affine:  # and the affine premise in the true payload (A68)
            pay["payload_error_affine"] = tuple(float(v) * r for v in cfg.payload_error_affine)
    else:
        pay = dict(payload_error=float(worst("max_payload_err")))
    return dict(**pay, observer_angle_bound_deg=tuple(map(float, eps[0])),
                observer_rate_bound_deg=tuple(map(float, eps[1])),
                accel_bound=tuple(map(float, worst("peak_accel"))))


def ratios(model, parts, stepmax):
    """(tightness, the a-priori bound per joint [deg], the largest half-width) of a model
    against the realised parts."""
    import numpy as np

    from studies.summary import tightness

    t = tightness(parts, model, sources="floor", stepmax=stepmax)
    tube = np.rad2deg(np.asarray(model.bounds.tube_e).max(axis=0))
    hw = np.maximum(-np.asarray(model.bounds.eta_lo), np.asarray(model.bounds.eta_hi)).max(axis=0)
    return t, dict(zip(JOINTS, map(float, tube))), dict(zip(JOINTS, map(float, hw)))


def rerun(cfg, model, seed, n, chunk=250):
    """The first n random samples of the run (seed) re-run with ``model`` (built from cfg):
    their reductions, for the ratios that depend on the sets (e_dot half-width, cost)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from exjax import montecarlo as mc
    from exjax import simulate as sim

    spec, key = sim.spec_of(cfg), jax.random.key(seed)
    f = jax.jit(jax.vmap(
        lambda i: mc.reduce_rollout(sim.rollout(model, mc.sample_one(model, cfg, key, i, spec), spec))))
    reds = []
    for s0 in range(0, n, chunk):
        reds.append({k: np.asarray(v) for k, v in f(jnp.arange(s0, min(s0 + chunk, n))).items()})
        print(f"[premise_floor] re-run {min(s0 + chunk, n)}/{n}", file=sys.stderr, flush=True)
    return {k: np.concatenate([r[k] for r in reds]) for k in reds[0]}


def main(argv=None):
    ap = Parser(prog="python -m studies.premise_floor", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=pathlib.Path, help="a studies.worst_case output folder (structured Omega_eta)")
    ap.add_argument("--rerun", type=nonneg_int, default=1000,
                    help="re-run this many of the run's random samples with all four premises at the worst realised, "
                         "for the ratios that depend on the sets (e_dot half-width, cost); 0: skip")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="write the table as JSON here")
    args = ap.parse_args(argv)
    check_writable(args.out)  # before minutes of model builds, not after
    summary_file = args.run_dir / "summary.json"
    if not summary_file.is_file():
        raise CliError(f"{args.run_dir}: no summary.json (not a worst_case output folder)")
    try:
        s = json.loads(summary_file.read_text())
        s["config"], s["samples"], s["seed"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise CliError(f"{summary_file}: not a worst_case summary ({e})") from None
    if not (args.run_dir / "bounds.npz").is_file():
        raise CliError(f"{args.run_dir}: no bounds.npz (a worst_case run before the per-step maxima were saved)")
    if s["config"].get("eta_method") != "structured" or s["config"].get("controller") == "pd":
        raise CliError(f"{args.run_dir}: premise_floor needs a run of the structured Omega_eta with sets")
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from exjax.config import from_dict
    from exjax.montecarlo import STEP_KEYS, step_maxima
    from studies import _store

    cfg = from_dict(s["config"])
    parts = [_store.load_samples(args.run_dir, mmap=False)]
    with np.load(args.run_dir / "bounds.npz") as b:
        stepmax = [{k: b[f"stepmax_{k}"] for k in STEP_KEYS if f"stepmax_{k}" in b.files}]
    adv = args.run_dir / "adversarial.npz"
    if adv.exists():
        with np.load(adv) as z:
            parts.append({k: z[k] for k in z.files})
        stepmax.append(step_maxima(parts[-1]))
    worst = realised_premises(parts, cfg)
    rows = {}
    variants = [("as stated", {})] + [(f"{p} at the worst realised",
                                       {k: v for k, v in worst.items() if k.startswith(p)})
                                      for p in PREMISES] + [
        ("all four at the worst realised", dict(worst))]
    from exjax import simulate as sim

    built = {}  # name -> (cfg, model), for the re-run
    for name, change in variants:
        print(f"[premise_floor] {name}", file=sys.stderr, flush=True)
        c = dataclasses.replace(cfg, **change).validate()
        built[name] = (c, sim.build_model(c))
        t, tube, hw = ratios(built[name][1], parts, stepmax)
        rows[name] = dict(change=change, tightness=t, tracking_bound_apriori_deg=tube, eta_halfwidth_max=hw)
    if args.rerun:
        from studies.summary import tightness

        n = min(args.rerun, int(s["samples"]))
        for name in ("as stated", "all four at the worst realised"):
            c, m = built[name]
            red = rerun(c, m, s["seed"], n)
            ok = red["finite"].astype(bool)
            rows[name]["rerun"] = dict(samples=n, tightness=tightness(red, m, sources=f"first {n} random, re-run"),
                                       median_realised_over_bound=float(np.nanmedian(red["median_cost_ratio"][ok])),
                                       premise_ratio_max=float(np.max(red["max_premise_ratio"][ok])),
                                       eta_violations=int(red["eta_violations"].sum()),
                                       containment_violations=int(red["containment_violations"].sum()))
    res = dict(run_dir=str(args.run_dir), samples=s["samples"], searched=len(parts) > 1,
               stated={p: getattr(cfg, p) for p in worst}, worst_realised=worst, variants=rows,
               meaning="ratios of bounds rebuilt with premises read off these samples: not guarantees, the "
                       "floor this method reaches with exact premises")
    print(f"{'variant':48s} " + " ".join(f"{k[:14]:>22s}" for k in ("eta_halfwidth_ratio", "edot_halfwidth_ratio",
                                                                     "apriori_ratio")))
    for name, r in rows.items():
        t = r["tightness"]
        print(f"{name:48s} " + " ".join(" ".join(f"{t[k][j]:6.2f}" for j in JOINTS) + "  "
                                         for k in ("eta_halfwidth_ratio", "edot_halfwidth_ratio", "apriori_ratio")))
    for name, r in rows.items():
        if "rerun" in r:
            x = r["rerun"]
            print(f"re-run of the first {x['samples']}, {name}: edot_halfwidth_ratio "
                  + " ".join(f"{x['tightness']['edot_halfwidth_ratio'][j]:.2f}" for j in JOINTS)
                  + f"; cost median realised / bound {x['median_realised_over_bound']:.3g}; largest premise ratio "
                  f"{x['premise_ratio_max']:.3f}")
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
