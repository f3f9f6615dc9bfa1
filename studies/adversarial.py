"""The worst-case study's adversarial extension (``studies.worst_case --adversarial K``):
K realisations searched by gradient ascent from the K worst random samples, their
reductions and realisations saved, their violations and premises added to the summary
and, where they break the guarantee, to its verdict."""
from __future__ import annotations

import sys
import time

import numpy as np

from studies.summary import broken_assumptions, describe_broken, intersample_counts, tightness


def add_adversarial(summary, args, model, cfg, spec, seed_key, arrays, stepmax, out_dir):
    """Run the search and update ``summary`` in place (its verdict included)."""
    from exjax import falsify as fz
    from exjax import montecarlo as mc
    from exjax import search
    from studies.worst_case import fmt

    t_adv = time.perf_counter()
    print(f"[worst_case] adversarial search: {args.adversarial} starts on {args.adversarial_objective}, "
          f"{args.adversarial_budget} simulation-equivalents", file=sys.stderr, flush=True)
    red, best, facts = search.adversarial_from(model, cfg, spec, seed_key, arrays, args.adversarial,
                                               args.adversarial_objective, args.adversarial_budget)
    np.savez(out_dir / "adversarial.npz", **red)
    np.savez(out_dir / "adversarial_realisations.npz", **{f: np.asarray(getattr(best, f)) for f in fz.FIELDS})
    facts.update(
        worst=fz.objective_worsts(red, cfg.controller),
        containment_violations=int(red["containment_violations"].sum()) if cfg.controller != "pd" else 0,
        cost_violations=int(red["cost_violations"].sum()) if cfg.controller != "pd" else 0,
        eta_violations=int(red["eta_violations"].sum()) if cfg.controller != "pd" else 0,
        tube_violations=int((red["max_tube_ratio"].max(axis=(-2, -1)) > 1 + 1e-9).sum())
        if cfg.controller != "pd" else 0,
        min_margin=float(np.min(red["min_margin"])) if cfg.controller != "pd" else None,
        failed_samples=int((~red["finite"].astype(bool)).sum()), wall_s=time.perf_counter() - t_adv,
        intersample=intersample_counts(red) if cfg.controller != "pd" else None,
        note="searched realisations are not independent draws: the scenario epsilon covers the random "
             "samples only")
    summary["adversarial"] = facts
    if cfg.controller != "pd":
        summary["tightness"] = tightness([arrays, red], model, sources="random and adversarial",
                                         stepmax=[stepmax, mc.step_maxima(red)])
    n_adv = (facts["containment_violations"] + facts["cost_violations"] + facts["eta_violations"]
             + facts["tube_violations"] + facts["failed_samples"])
    if cfg.controller != "pd":
        kc, rho = np.asarray(best.kc), np.asarray(best.rho)
        meta = dict(kc_min=kc.min(-1), kc_max=kc.max(-1), rho_min=rho.min(-1), rho_max=rho.max(-1),
                    mass_scale=np.asarray(best.mass_scale))
        facts["assumptions"] = broken_assumptions({**red, **meta}, cfg)
        n_prem = facts["assumptions"]["samples_any_broken"]
        if n_prem and not n_adv:  # a searched realisation inside the ranges broke a premise
            summary["guarantee_held"] = False
            summary["verdict"] = (f"guarantee not claimed: {n_prem} of {args.adversarial} searched realisations "
                                  f"(inside the ranges) broke a premise ({describe_broken(facts['assumptions'])}); "
                                  f"no containment, cost, eta-bound or tube violation among them or the "
                                  f"{summary['samples']} random samples")
    if n_adv and cfg.controller != "pd":  # a searched realisation inside the ranges that breaks a
        summary["guarantee_held"] = False  # bound, or diverges, voids the guarantee
        summary["verdict"] += (f"; the adversarial search found {facts['containment_violations']} containment, "
                               f"{facts['cost_violations']} cost, {facts['eta_violations']} eta-bound and "
                               f"{facts['tube_violations']} tube violations and {facts['failed_samples']} "
                               "failed samples")
    if "warning" in facts:
        print(f"[worst_case] warning: {facts['warning']}", file=sys.stderr, flush=True)
    o = args.adversarial_objective
    print(f"[worst_case] adversarial worst {o}: {fmt(facts['worst'][o])} against the random "
          f"{fmt(summary['objectives_random'][o])} ({facts['wall_s']:.0f} s)", file=sys.stderr, flush=True)
