"""The worst-case study's adversarial extension (``studies.worst_case --adversarial K``):
K realisations searched by gradient ascent from the K worst random samples, their
reductions and realisations saved, their violations and premises added to the summary
and, where they break the guarantee, to its verdict."""
from __future__ import annotations

import sys
import time

import numpy as np

from studies.summary import assumption_masks, broken_assumptions, describe_broken, intersample_counts, tightness


def search_objectives(model, cfg, spec, seed_key, arrays, k, objectives, budget, stepmax=None, rounds=1):
    """K realisations searched for each objective (each from the K worst random samples of
    that objective, within ``budget``), pooled: (reductions, realisations, facts), the facts
    summed over the objectives with each one's own under ``per_objective`` ("OBJ (round r)"
    from the second round on). ``stepmax``: the run's per-step maxima with the samples
    attaining them (worst_noise aims at those). ``rounds`` > 1: each searched objective
    again, from the K worst of the random samples and every realisation found so far,
    constructed ones included (session 29: the chain constructed noise -> gradient ascent
    broke premises that neither broke alone). ``facts["first_round_searched"]``: the rows
    searched from random samples alone."""
    import jax

    from exjax import search

    reds, bests, per, plain = [], [], {}, []

    def pooled():
        return ({key: np.concatenate([r[key] for r in reds]) for key in reds[0]},
                jax.tree_util.tree_map(lambda *a: np.concatenate(a), *bests))

    # worst_noise last: it also aims its noise at the searched realisations where they are worse
    order = sorted(objectives, key=lambda o: o == "worst_noise")
    plan = [(o, 1) for o in order] + [(o, r) for r in range(2, rounds + 1) for o in order if o != "worst_noise"]
    for o, rnd in plan:
        t0 = time.perf_counter()
        if o == "worst_noise":  # constructed, not searched: its own count of realisations
            red, best, f = search.worst_noise_from(model, cfg, spec, seed_key, arrays, stepmax,
                                                   pooled() if reds else None)
        else:
            red, best, f = search.adversarial_from(model, cfg, spec, seed_key, arrays, k, o, budget,
                                                   extra=pooled() if rnd > 1 else None)
        f["wall_s"] = time.perf_counter() - t0
        plain.append(np.full(f["k"], rnd == 1 and o != "worst_noise"))
        reds.append(red), bests.append(best)
        name = o if rnd == 1 else f"{o} (round {rnd})"
        per[name] = f
        print(f"[worst_case] adversarial {name}: {f['k']} realisations, {f['sims_used']:.0f} simulation-equivalents "
              f"({f['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    red, best = pooled()
    first = per[objectives[0]]
    facts = dict(objective=", ".join(objectives), objectives=list(objectives), k=sum(f["k"] for f in per.values()),
                 k_per_objective=k, budget=budget, sims_used=sum(f["sims_used"] for f in per.values()),
                 grad_cost_sims=max(f["grad_cost_sims"] for f in per.values()),
                 start_indices=[i for f in per.values() for i in f["start_indices"]],
                 steps=min(f["steps"] for f in per.values()), starts_searched=first["starts_searched"],
                 per_objective=per, rounds=rounds, first_round_searched=np.concatenate(plain))
    warn = [f"{o}: {f['warning']}" for o, f in per.items() if "warning" in f]
    if warn:
        facts["warning"] = "; ".join(warn)
    return red, best, facts


def add_adversarial(summary, args, model, cfg, spec, seed_key, arrays, stepmax, out_dir):
    """Run the search (``args.adversarial_objective``: one or several) and update ``summary``
    in place (its verdict included)."""
    from exjax import falsify as fz
    from exjax import montecarlo as mc
    from studies.worst_case import fmt

    t_adv = time.perf_counter()
    objectives = list(dict.fromkeys(args.adversarial_objective))  # each once, in the order given
    print(f"[worst_case] adversarial search: {args.adversarial} starts on each of {', '.join(objectives)}, "
          f"{args.adversarial_budget} simulation-equivalents each", file=sys.stderr, flush=True)
    red, best, facts = search_objectives(model, cfg, spec, seed_key, arrays, args.adversarial, objectives,
                                         args.adversarial_budget, stepmax, getattr(args, "adversarial_rounds", 1))
    plain = facts.pop("first_round_searched")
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
        if plain.any() and not plain.all():  # what the searches from random samples alone found
            srch = {key: v[plain] for key, v in red.items()}
            summary["tightness_without_worst_noise"] = tightness(
                [arrays, srch], model, sources="random and searched", stepmax=[stepmax, mc.step_maxima(srch)])
    if cfg.controller != "pd":
        facts["assumptions"], broken, bad = searched_masks(red, best, cfg)
        facts["violating_with_premises_held"] = int((bad & ~broken).sum())
        facts["violating_with_a_premise_broken"] = int((bad & broken).sum())
        adversarial_verdict(summary, facts, broken, bad, facts["k"])
        if broken.any() and not broken.all():  # the worst found where the bounds' premises held
            held = {key: v[~broken] for key, v in red.items()}
            summary["tightness_premises_held"] = tightness(
                [arrays, held], model, sources="random and the searched that kept every premise",
                stepmax=[stepmax, mc.step_maxima(held)])
    if "warning" in facts:
        print(f"[worst_case] warning: {facts['warning']}", file=sys.stderr, flush=True)
    for o in (o for o in objectives if o in facts["worst"]):  # worst_noise has no objective of its own
        print(f"[worst_case] adversarial worst {o}: {fmt(facts['worst'][o])} against the random "
              f"{fmt(summary['objectives_random'][o])}", file=sys.stderr, flush=True)
    print(f"[worst_case] adversarial search done ({facts['wall_s']:.0f} s)", file=sys.stderr, flush=True)


def searched_masks(red, best, cfg):
    """Of searched realisations ``best`` and their reductions ``red``: (the per-premise counts,
    (K,) a premise broke, (K,) a bound broke or the sample failed)."""
    kc, rho = np.asarray(best.kc), np.asarray(best.rho)
    meta = dict(kc_min=kc.min(-1), kc_max=kc.max(-1), rho_min=rho.min(-1), rho_max=rho.max(-1),
                mass_scale=np.asarray(best.mass_scale), contact_length=np.asarray(best.contact_length))
    broken = np.any(np.stack(list(assumption_masks({**red, **meta}, cfg).values())), axis=0)
    bad = ((red["containment_violations"] > 0) | (red["cost_violations"] > 0) | (red["eta_violations"] > 0)
           | (red["max_tube_ratio"].max(axis=(-2, -1)) > 1 + 1e-9) | ~red["finite"].astype(bool))
    return broken_assumptions({**red, **meta}, cfg), broken, bad


def adversarial_verdict(summary, facts, broken, bad, k):
    """Update the verdict in place from the K searched realisations: ``broken`` (K,) a premise
    broke, ``bad`` (K,) a bound broke or the sample failed. As for the random samples
    (``summary.summarise``), a bound broken in any of them voids the guarantee (NOT held),
    with those whose premises also broke counted apart (premises are judged per sample, so
    a premise that broke after the bound excuses nothing); a premise broken with no bound
    broken voids its claim (not claimed). The random samples' own verdict is kept where it
    already was not 'held'."""
    found = (f"{facts['containment_violations']} containment, {facts['cost_violations']} cost, "
             f"{facts['eta_violations']} eta-bound and {facts['tube_violations']} tube violations and "
             f"{facts['failed_samples']} failed samples")
    n_prem = facts["assumptions"]["samples_any_broken"]
    random_held, random_verdict = summary["guarantee_held"], summary["verdict"]
    premises = f"premises broken in {n_prem} ({describe_broken(facts['assumptions'])})"
    if bad.any():
        summary["guarantee_held"], summary["violations_found"] = False, True
        both = int((bad & broken).sum())
        summary["verdict"] = (f"guarantee NOT held: {int(bad.sum())} of {k} searched realisations (inside the ranges) "
                              f"broke a bound ({found}"
                              + (f"; {both} of them also broke a premise" if both else "; every premise held in them")
                              + ")" + (f"; {premises}" if n_prem else "")
                              + ("" if random_held else f"; the random samples: {random_verdict}"))
    elif n_prem:
        summary["guarantee_held"] = False
        adv = (f"{n_prem} of {k} searched realisations (inside the ranges) broke a premise "
               f"({describe_broken(facts['assumptions'])}); no containment, cost, eta-bound or tube violation "
               "among them")
        summary["verdict"] = (f"guarantee not claimed: {adv}; none in the {summary['samples']} random samples"
                              if random_held else f"{random_verdict}; adversarial search: {adv}")
