"""Remake a worst-case report from its saved results, without rerunning.

    python -m studies.report DIR
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import numpy as np

from exjax import disturbance as dist
from exjax.report import PAPER_DEG
from studies._cli import CliError, Parser, run_cli

JOINTS = ("boom", "stick", "bucket")
CUT_DEPTH_M = 0.34  # the paper's 1.2 cm = 3.5 % implies percentages of the cut depth


def _stats(x):
    return dict(max=float(np.max(x)), p99=float(np.percentile(x, 99)), mean=float(np.mean(x)))


def assumption_masks(a, cfg):
    """Per sample, each premise of the guarantee that it broke (name -> (N,) bool).

    The guarantee is conditional: soil inside the controller's ranges, the true arm
    equal to the nominal one, the noise inside its bound; for the envelope, the cut depth
    inside the one it assumed; for the derived Omega_eta, |a - qdd| <= M with the payload
    error, |a| and the payload inside the stated values M was built from; with a tube,
    |delta_a| inside the bound the tube rests on."""
    zero = np.zeros(a["finite"].shape, bool)
    kc_lo, kc_hi = cfg.kc_range
    r_lo, r_hi = cfg.rho_range
    sets_on = cfg.controller != "pd"
    derived = cfg.eta_method in ("derived", "structured") and sets_on
    m = dict(samples_outside_soil_ranges=((a["kc_min"] < kc_lo) | (a["kc_max"] > kc_hi) | (a["rho_min"] < r_lo)
                                          | (a["rho_max"] > r_hi)) if "kc_max" in a else zero,
             samples_with_arm_mismatch=np.any(np.abs(a["mass_scale"] - 1.0) > 1e-12, axis=-1),
             samples_noise_above_bound=a["noise_violations"] > 0 if "noise_violations" in a else zero,
             samples_payload_error_above_stated=a["max_payload_err"] > cfg.payload_error if derived else zero,
             samples_accel_above_stated=np.any(a["peak_accel"] > np.asarray(cfg.accel_bound), axis=-1)
             if derived else zero,
             samples_mismatch_premise_failed=a["mismatch_violations"] > 0 if derived else zero,
             samples_deeper_than_envelope=a["depth_violations"] > 0
             if cfg.eta_method in ("envelope", "derived", "structured") and sets_on else zero,
             samples_payload_above_cap=a["payload_cap_violations"] > 0 if derived else zero,
             samples_observer_error_above_stated=np.any(a["max_observer_err"] > np.deg2rad(np.stack(
                 [cfg.observer_angle_bound_deg, cfg.observer_rate_bound_deg])), axis=(-2, -1))
             if cfg.eta_method == "structured" and sets_on else zero)
    m["samples_delta_a_above_bound"] = a["da_violations"] > 0 if sets_on and "da_violations" in a else zero
    return m


def broken_assumptions(a, cfg):
    """Per-assumption counts of the samples that broke it (summary.json "assumptions")."""
    masks = assumption_masks(a, cfg)
    out = {k: int(v.sum()) for k, v in masks.items()}
    out["samples_any_broken"] = int(np.any(np.stack(list(masks.values())), axis=0).sum())
    return out


def checked_premises(cfg, model, has_tube):
    """The premises of the guarantee that every run checks, in words (the verdict lists them)."""
    out = [f"angle noise within +-{cfg.noise_deg:g} deg (every sample the loop uses)",
           "soil k_c and rho_s inside the controller's ranges, the true arm the nominal one (per sample)",
           "every disturbance w_k inside B_d Omega_eta (every control step)"]
    if cfg.eta_method in ("envelope", "derived", "structured") and cfg.controller != "pd":
        out.append(f"cut depth of the true and the estimated state within the envelope's (the plan's +- {cfg.eta_window} periods + "
                   f"{100 * cfg.eta_depth_margin:g} cm, every 1 ms substep)")
    if cfg.eta_method in ("derived", "structured") and cfg.controller != "pd":
        acc = ", ".join(f"{v:g}" for v in cfg.accel_bound)
        out.append(f"|a - qdd| <= M, payload error <= {cfg.payload_error:g} kg, |a| <= ({acc}) rad/s^2 "
                   f"(every 1 ms substep)")
        out.append(f"payload <= {float(model.payload_cap):.0f} kg, the |D^-1| grid's cap (every control step)")
    if cfg.eta_method == "derived" and cfg.controller != "pd":
        rho = float(dist.contraction_factor(model, cfg))
        out.append(f"the friction fixed point contracts (rho = {rho:.3f} < 1, at build)")
    if cfg.eta_method == "structured" and cfg.controller != "pd":
        a0 = ", ".join(f"{v:g}" for v in cfg.observer_angle_bound_deg)
        a1 = ", ".join(f"{v:g}" for v in cfg.observer_rate_bound_deg)
        out.append(f"the inner observer's error within ({a0}) deg and ({a1}) deg/s (every 1 ms substep)")
    if has_tube:
        out.append("|e| and |e_dot| inside the a-priori tube and |delta_a| inside its bound (every 1 ms substep)")
    return out


def describe_broken(x):
    names = dict(samples_outside_soil_ranges="soil outside the assumed ranges",
                 samples_with_arm_mismatch="true arm differs from the nominal",
                 samples_noise_above_bound="angle noise above its bound",
                 samples_payload_error_above_stated="payload error above the stated bound",
                 samples_accel_above_stated="|a| above the stated bound",
                 samples_mismatch_premise_failed="|a - qdd| above its bound",
                 samples_deeper_than_envelope="cut deeper than the envelope assumed",
                 samples_payload_above_cap="payload above the |D^-1| grid's cap",
                 samples_delta_a_above_bound="|delta_a| above the a-priori tube's bound",
                 samples_observer_error_above_stated="inner observer's error above the stated bound")
    return ", ".join(f"{names[k]}: {v}" for k, v in x.items() if k in names and v)


def intersample_counts(a, sel=None):
    """Per joint, the samples whose peak error at the 1 ms substeps exceeds the largest
    extent of their own posterior sets, which bound the error at the control steps only."""
    if "peak_e_sub" not in a:
        return None
    sel = np.ones(a["finite"].shape, bool) if sel is None else sel
    over = a["peak_e_sub"][sel] > a["track_bound"][sel]
    return dict(samples_1ms_peak_above_own_set_bound={j: int(over[:, i].sum()) for i, j in enumerate(JOINTS)},
                samples=int(sel.sum()),
                largest_1ms_peak_over_own_set_bound={j: float(np.max(a["peak_e_sub"][sel, i] / a["track_bound"][sel, i]))
                                                     for i, j in enumerate(JOINTS)})


def _has_tube(model):
    """Whether the model carries an a-priori tube (inf or zeros where none was computed)."""
    tube = np.asarray(model.tube_e)
    return bool(np.all(np.isfinite(tube)) and np.any(tube > 0))


def tightness(arrays, model, sources="random", stepmax=None):
    """Each bound over the worst found, per joint (MODEL.md: targets <= 3, <= 5, <= 3).

    arrays: one dict of per-sample reductions, or several (random, adversarial) whose
    finite samples are pooled; stepmax: their per-step maxima (``montecarlo.step_maxima``),
    one dict or a list, where the per-step arrays are not kept per sample. eta_halfwidth_ratio: median over control steps of Omega_eta's
    half-width over the largest |eta| of any sample in that period (and its peak version:
    largest half-width over largest |eta|); edot_halfwidth_ratio: median over control
    steps of the largest e_dot half-width of any sample's Omega_r over the largest true
    |e_dot| of any sample at that step; apriori_ratio: the a-priori tube's largest |e|
    bound over the largest |e| at any substep. None where no tube exists.
    """
    parts = arrays if isinstance(arrays, (list, tuple)) else [arrays]
    ok = [p["finite"].astype(bool) for p in parts]
    from exjax.montecarlo import STEP_KEYS, step_maxima

    cat = {"peak_e_sub": np.concatenate([p["peak_e_sub"][o] for p, o in zip(parts, ok)])}
    sm = stepmax if stepmax is not None else [step_maxima(p) for p in parts]
    sm = sm if isinstance(sm, (list, tuple)) else [sm]
    cat.update({k: np.stack([x[k] for x in sm]) for k in STEP_KEYS})  # (sources, n, 3)
    hw = np.maximum(-np.asarray(model.eta_lo), np.asarray(model.eta_hi))  # (n, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta_step = hw / cat["step_eta"].max(axis=0)
        edot_step = cat["step_edot_halfwidth"].max(axis=0) / cat["step_edot"].max(axis=0)
    tube = np.asarray(model.tube_e)
    has_tube = _has_tube(model)
    worst_e = cat["peak_e_sub"].max(axis=0)
    out = dict(sources=sources, samples=int(sum(o.sum() for o in ok)),
               eta_halfwidth_ratio={}, eta_halfwidth_ratio_peak={}, edot_halfwidth_ratio={}, apriori_ratio={},
               targets=dict(eta_halfwidth_ratio=3, edot_halfwidth_ratio=5, apriori_ratio=3))
    for i, j in enumerate(JOINTS):
        out["eta_halfwidth_ratio"][j] = float(np.nanmedian(eta_step[:, i]))
        out["eta_halfwidth_ratio_peak"][j] = float(hw[:, i].max() / cat["step_eta"][:, :, i].max())
        out["edot_halfwidth_ratio"][j] = float(np.nanmedian(edot_step[1:, i]))  # step 0: the initial set
        out["apriori_ratio"][j] = float(tube[:, i].max() / worst_e[i]) if has_tube else None
    return out


def summarise(a, cfg, args, model, timing, stepmax=None):
    """summary.json contents from the per-sample arrays."""
    from exjax.montecarlo import scenario_epsilon

    n = int(a["index"].shape[0])
    ok = a["finite"].astype(bool)
    failed = int((~ok).sum())
    steps = int(model.eta_lo.shape[0])
    sets_on = cfg.controller != "pd"
    sel = ok if ok.any() else np.ones_like(ok)
    track = {j: _stats(np.rad2deg(a["max_e"][sel, i])) for i, j in enumerate(JOINTS)}
    bound = {j: (float(np.rad2deg(np.nanmax(a["track_bound"][sel, i]))) if sets_on else None)
             for i, j in enumerate(JOINTS)}
    checks = n * steps * 3
    cont_v = int(a["containment_violations"].sum()) if sets_on else 0
    cost_v = int(a["cost_violations"].sum()) if sets_on else 0
    eta_v = int(a["eta_violations"].sum()) if sets_on else 0
    tube = np.asarray(model.tube_e)
    has_tube = sets_on and _has_tube(model)
    apriori = {j: float(np.rad2deg(tube[:, i].max())) for i, j in enumerate(JOINTS)} if has_tube else None
    tube_v = int((a["max_tube_ratio"].max(axis=(-2, -1)) > 1 + 1e-9).sum()) if has_tube else 0
    da_v = int(a["da_violations"].sum()) if has_tube else 0
    clean = sets_on and failed == 0 and cont_v == 0 and cost_v == 0 and eta_v == 0 and tube_v == 0
    assumptions = broken_assumptions(a, cfg)
    n_broken = assumptions["samples_any_broken"]
    held = clean and n_broken == 0
    checked = checked_premises(cfg, model, has_tube)
    found = (f"{cont_v} containment, {cost_v} cost and {eta_v} eta-bound violations (of the checks)"
             + (f", {tube_v} samples outside the a-priori tube" if has_tube else ""))
    if not sets_on:
        verdict = "no guarantee claimed (pd controller has no information sets)"
    elif clean and n_broken:
        verdict = (f"guarantee not claimed: the assumptions behind it were broken in {n_broken} of {n} samples "
                   f"({describe_broken(assumptions)}); no containment, cost, eta-bound or tube violation was "
                   f"found, so the bounds' conservatism absorbed it")
    elif held:
        verdict = ("guarantee held: no containment, cost, eta-bound" + (" or a-priori-tube" if has_tube else "")
                   + " violation; checked and inside their ranges: " + "; ".join(checked))
    else:
        verdict = (f"guarantee NOT held: {found}, {failed} failed samples"
                   + (f"; assumptions broken in {n_broken} samples ({describe_broken(assumptions)})" if n_broken else ""))
    tube_facts = None
    if has_tube:
        r = a["max_tube_ratio"][sel]  # (N, 2, 3)
        tube_facts = dict(max_e_over_tube={j: float(r[:, 0, i].max()) for i, j in enumerate(JOINTS)},
                          max_edot_over_tube={j: float(r[:, 1, i].max()) for i, j in enumerate(JOINTS)},
                          max_e_over_tube_after_first_period={
                              j: float(a["max_tube_ratio_after"][sel][:, 0, i].max()) for i, j in enumerate(JOINTS)},
                          samples_outside_tube=tube_v, delta_a_bound_violations=da_v,
                          meaning="a-priori bounds on |e| and |e_dot| at every 1 ms instant, from the initial set, "
                                  "the mismatch bound M and the noise bound (exjax.tube); a ratio above 1 is a "
                                  "sample outside its tube; in the first period the tube is the initial set, which the sampler fills")
    return dict(
        samples=n, seed=args.seed, controller=cfg.controller, structure=cfg.structure, dtype=args.dtype,
        verdict=verdict, guarantee_held=bool(held), violations_found=bool(sets_on and not clean),
        assumptions=assumptions, checked=checked if sets_on else [],
        tracking_error_deg=track, tracking_bound_deg=bound,
        digging_error=dict(max_cm=float(100 * a["max_tip_err"][sel].max()),
                           max_percent=float(100 * a["max_tip_err"][sel].max() / CUT_DEPTH_M)),
        tracking_bound_apriori_deg=apriori,
        tightness=tightness(a, model, stepmax=stepmax) if sets_on else None,
        tube=tube_facts,
        cost=dict(max_realised_over_bound=float(np.nanmax(a["max_cost_ratio"][sel])) if sets_on else None,
                  median_realised_over_bound=float(np.nanmedian(a["median_cost_ratio"][sel])) if sets_on else None,
                  violations=cost_v, checks=checks if sets_on else 0,
                  violations_while_assumptions_held=int(a["cost_violations_premise"].sum()) if sets_on else 0),
        containment=dict(checks=checks if sets_on else 0, violations=cont_v,
                         violations_while_assumptions_held=int(a["containment_violations_premise"].sum()) if sets_on else 0,
                         steps_with_assumptions_held=int(a["premise_steps"].sum()) * 3 if sets_on else 0),
        eta_bound=dict(checks=checks if sets_on else 0, violations=eta_v, method=cfg.eta_method,
                       mismatch_violations=int(a["mismatch_violations"].sum()) if sets_on else 0,
                       max_payload_error_kg=float(a["max_payload_err"][sel].max()),
                       max_cut_depth_m=float(a["max_depth"][sel].max()),
                       envelope_depth_m=float(np.max(model.depth_bound)) if np.isfinite(np.max(model.depth_bound))
                       else None,
                       peak_commanded_accel=[float(v) for v in a["peak_accel"][sel].max(axis=0)]),
        empty_sets=int(a["empty_sets"].sum()),
        failed_samples=failed,
        peak_torque_kNm={j: float(a["peak_tau"][sel, i].max() / 1e3) for i, j in enumerate(JOINTS)},
        intersample=intersample_counts(a, sel) if sets_on else None,
        scenario=dict(beta=1e-3, epsilon=scenario_epsilon(n, 1e-3), beta_6=1e-6, epsilon_6=scenario_epsilon(n, 1e-6)),
        timing=timing,
        config=dataclasses.asdict(cfg),
    )


OBJECTIVE_TEXT = dict(boom="boom peak |e| [deg]", stick="stick peak |e| [deg]", bucket="bucket peak |e| [deg]",
                      digging="peak tip-path error [cm]",
                      containment="smallest containment margin (below 0: set lost the true state)",
                      eta="largest eta over its bound (above 1: outside Omega_eta)",
                      cost="largest realised cost over its bound (above 1: violated)",
                      tube="largest |e| or |e_dot| over the a-priori tube after 0.1 s (above 1: violated)",
                      premise="largest realised value over its stated premise (above 1: premise broken)",
                      observer="inner observer's |Kp eps0 + Kv eps1| over its noise-only bound (1-1.3 s)")


def objective_na(k, s):
    """Why an objective means nothing for this run (None where it applies)."""
    cfg = s["config"]
    if k == "tube" and not s.get("tube"):
        return "n/a (no a-priori tube)"
    if k == "observer" and cfg["structure"] != "two_rate":
        return "n/a (no inner observer)"
    if k == "premise" and (cfg["eta_method"] not in ("derived", "structured") or cfg["controller"] == "pd"):
        return f"n/a (the {cfg['eta_method']} Omega_eta states no such premises)"
    if k in ("containment", "eta", "cost") and cfg["controller"] == "pd":
        return "n/a (pd: no sets)"
    return None


def premise_applies(name, cfg):
    """Whether a premise of assumption_masks is one of this configuration's (cfg: a dict)."""
    sets_on = cfg["controller"] != "pd"
    m = cfg["eta_method"]
    if name in ("samples_payload_error_above_stated", "samples_accel_above_stated", "samples_mismatch_premise_failed",
                "samples_payload_above_cap"):
        return sets_on and m in ("derived", "structured")
    if name == "samples_deeper_than_envelope":
        return sets_on and m in ("envelope", "derived", "structured")
    if name == "samples_observer_error_above_stated":
        return sets_on and m == "structured"
    if name == "samples_delta_a_above_bound":
        return sets_on and cfg["structure"] == "two_rate" and m in ("derived", "structured")
    return True


def _objectives_table(s):
    """Random worst of every falsification objective, and the adversarial one beside it."""
    from exjax.report import table

    adv = s.get("adversarial")
    rows, inter = [], []
    for k, v in s["objectives_random"].items():
        na = objective_na(k, s)
        if na:
            rows.append([OBJECTIVE_TEXT.get(k, k), na, *([] if adv is None else ["-", "-"])])
            continue
        w = None if adv is None else adv["worst"].get(k)
        ratio = "-" if (w is None or v in (None, 0) or k == "containment") else f"{w / v:.2f}"
        rows.append([OBJECTIVE_TEXT.get(k, k), "-" if v is None else f"{v:.4g}",
                     *([] if adv is None else ["-" if w is None else f"{w:.4g}", ratio])])
    head = ["objective (errors every 1 ms substep)", f"worst of {s['samples']} random samples"]
    for name, x in (("random", s.get("intersample")), ("adversarial", (adv or {}).get("intersample"))):
        if x:
            n = x["samples_1ms_peak_above_own_set_bound"]
            r = x["largest_1ms_peak_over_own_set_bound"]
            text_is = ", ".join(f"{j} {n[j]} (up to {r[j]:.2f}x)" for j in JOINTS)
            inter.append(f"<li>{name}: {text_is} of {x['samples']}</li>")
    text = ("<p>Exact values of the falsification objectives (exjax.falsify), the tracking errors "
            "measured at every 1 ms plant substep rather than only at the 0.1 s control steps.</p>")
    if inter:
        text += ("<p>The posterior set bound holds at the control steps only. Samples whose peak error "
                 "<b>between</b> control steps exceeded the largest e-extent of their own sets (by joint):</p><ul>"
                 + "".join(inter) + "</ul>")
    if adv is not None:
        head += [f"worst of {adv['k']} adversarial", "adversarial / random"]
        text += (f"<p>The {adv['k']} adversarial realisations were searched by gradient ascent on "
                 f"<b>{adv['objective']}</b> from the {adv['k']} worst random samples ({adv['sims_used']:.0f} "
                 f"simulation-equivalents, a gradient counting {adv['grad_cost_sims']:.1f}). They are not "
                 f"independent draws: the scenario epsilon below covers the random samples only. Among them: "
                 f"{adv['containment_violations']} containment, {adv['cost_violations']} cost and "
                 f"{adv['eta_violations']} eta-bound violations, {adv['failed_samples']} failed samples.</p>"
                 + (f"<p class=\"bad\">{adv['warning']}</p>" if adv.get("warning") else ""))
    return text + table(rows, head)


def _apriori_section(s, st):
    from exjax.report import table

    adv = s.get("adversarial", {}).get("worst", {})
    rand = s.get("objectives_random", {})
    rows = []
    for j in JOINTS:
        b = s["tracking_bound_apriori_deg"][j]
        worst = max(rand.get(j, 0.0), adv.get(j, 0.0) or 0.0)
        rows.append([j, bound_cell(b, st["tube"], "{:.3g}"), f"{rand.get(j, float('nan')):.3f}",
                     f"{adv[j]:.3f}" if j in adv else "-", f"{b / worst:.1f}" if worst else "-",
                     bound_cell(s["tracking_bound_deg"][j], st["set"]), PAPER_DEG[j]])
    t = s.get("tightness") or {}
    trows = [[k, *(f'{t[k][j]:.1f}' if t.get(k, {}).get(j) is not None else "-" for j in JOINTS),
              t.get("targets", {}).get(k, "-")]
             for k in ("eta_halfwidth_ratio", "eta_halfwidth_ratio_peak", "edot_halfwidth_ratio", "apriori_ratio")
             if k in t]
    c = s["cost"]
    word = st["tube"] or "-"
    return (table(rows, ["joint", "a-priori bound [deg]", "worst random, 1 ms [deg]", "worst adversarial [deg]",
                         "bound / worst", "posterior set bound, 0.1 s [deg]", "paper [deg]"])
            + f"<p>The a-priori bound ({word}; samples outside the tube "
              f"{s['tube']['samples_outside_tube'] if s.get('tube') else '-'}) is known before any sample runs: "
              "the largest |e| the tube allows over the dig, whatever the soil within its ranges and the noise within "
              "its bound, as long as the premises listed in the verdict hold (each is checked at every 1 ms substep). "
              "The posterior set bound is the e-extent of the information set after each measurement, at the "
              "control steps only.</p>"
            + f"<p>Tightness ({t.get('sources', 'random')} samples): each bound over the worst found; a large ratio "
              "is a defect, whatever the verdict.</p>"
            + table(trows, ["ratio", *JOINTS, "target"])
            + f"<p>Realised cost over its guaranteed bound: median {c.get('median_realised_over_bound', float('nan')):.2g}, "
              f"max {c['max_realised_over_bound']:.2g} (target: median at least 0.1).</p>")


def _ingredients_section(s, bnd, a, ok, fig_to_img, table):
    import matplotlib.pyplot as plt

    ing = s["omega_eta_ingredients"]
    names = [k for k in ing["bound_max"] if k != "total"] + ["total"]
    rows = [[k, *(f'{ing["bound_max"][k][j]:.1f}' for j in JOINTS)] for k in names]
    rr = ing["realised_max_random"]
    rows += [[f"realised |{k}| (random, max)", *(f"{rr[k][j]:.1f}" for j in JOINTS)] for k in rr]
    tt = np.arange(bnd["part_total"].shape[0]) * s["config"]["ts"]
    # per-step maxima over the samples (older runs kept them per sample)
    realised = (bnd["stepmax_step_eta"] if "stepmax_step_eta" in bnd
                else a["step_eta"][ok].max(axis=0) if "step_eta" in a else None)
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.4))
    for i, j in enumerate(JOINTS):
        for k in names:
            axs[i].semilogy(tt, np.maximum(bnd[f"part_{k}"][:, i], 1e-2), lw=2 if k == "total" else 1, label=k)
        if realised is not None:
            axs[i].semilogy(tt, realised[:, i], "k.", ms=3, label="realised |eta|, max")
        axs[i].set_title(j), axs[i].set_xlabel("time t [s]")
        axs[i].set_ylim(1e-1, None)
    axs[0].set_ylabel("per period [rad/s^2]")
    axs[0].legend(fontsize=6)
    fig.tight_layout()
    return (table(rows, ["part of Omega_eta's half-width (max over the dig) [rad/s^2]", *JOINTS]) + fig_to_img(fig)
            + "<p>Each line is one part of the bound per control period; the parts add up to the half-width "
              "(total). Dots: the largest |eta| of any sample in that period. docs/estimator.md explains each part; "
              "python -m studies.ingredients splits the realised mismatch the same way.</p>")


def bound_states(s):
    """Per bound the page may draw: 'held', 'VIOLATED' or 'not claimed' (premises broken, or
    no finite sample), None where the controller has none. A bound is drawn only where held."""
    if s["controller"] == "pd":
        return dict(set=None, cost=None, eta=None, tube=None)
    adv = s.get("adversarial") or {}
    claimed = s["guarantee_held"] or s.get("violations_found")
    premise_broken = s.get("assumptions", {}).get("samples_any_broken", 0) > 0 or (
        adv.get("assumptions", {}).get("samples_any_broken", 0) > 0)

    def state(n_viol):
        if n_viol:
            return "VIOLATED"
        if premise_broken or s["failed_samples"] or not claimed and not s["guarantee_held"]:
            return "not claimed"
        return "held"

    tube = s.get("tube")
    return dict(set=state(s["containment"]["violations"] + adv.get("containment_violations", 0)),
                cost=state(s["cost"]["violations"] + adv.get("cost_violations", 0)),
                eta=state(s["eta_bound"]["violations"] + adv.get("eta_violations", 0)),
                tube=None if not tube else state(tube["samples_outside_tube"] + adv.get("tube_violations", 0)))


def bound_cell(value, state, fmt="{:.3f}"):
    """A table cell for a bound: the value where it held, else what became of it."""
    if state is None or value is None:
        return "-"
    v = fmt.format(value)
    return v if state == "held" else f"{state} ({v})"


def page_verdict(s):
    """The verdict box of the worst-case page."""
    from exjax.report import GUARANTEE_MEANING, Verdict, paper_accuracy

    adv = s.get("adversarial")
    if s["controller"] == "pd":
        status, head = "info", "No guarantee claimed: the pd controller has no information sets"
    elif s["guarantee_held"]:
        status, head = "held", "Guarantee held"
    elif s.get("violations_found") or (adv and (adv.get("containment_violations") or adv.get("cost_violations")
                                                or adv.get("eta_violations") or adv.get("tube_violations")
                                                or adv.get("failed_samples"))):
        status, head = "violated", "Guarantee NOT held: violations found"
    else:
        status, head = "unclaimed", "Guarantee not claimed: premises broken (no bound violated)"
    text = s["verdict"]
    if "; checked and inside their ranges: " in text:
        text = text.split("; checked and inside their ranges: ")[0] + "."
    worst = {j: s["tracking_error_deg"][j]["max"] for j in JOINTS}
    searched = f" and {adv['k']} searched realisations" if adv else ""
    details = [text,
               f"{s['samples']} random samples (seed {s['seed']}, controller {s['controller']}, structure "
               f"{s['structure']}){searched}; "
               f"{s['failed_samples']} failed (NaN or diverged) samples: counted, marked in the plots, never dropped.",
               paper_accuracy(worst, s["digging_error"]["max_cm"], "worst of the random samples at the control steps")]
    if max(worst.values()) > 180:
        details.append(f"Errors up to {max(worst.values()):.0f} deg: the arm was lost (the joints wound past half a "
                       "turn); these are not tracking errors of a working loop.")
    return Verdict(head, status, details, s.get("checked", []), GUARANTEE_MEANING)


def _hist(ax, x, unit, label, paper=None, bound=None, bound_state=None, failed=0, log_x=None):
    """A histogram with its axis labels, log bins where the values span decades, the paper's
    threshold (green), a bound only where it held (red; else named in the legend as not
    drawn) and the failed samples named."""
    import matplotlib.ticker as mt

    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    pos = x[x > 0]
    if log_x is None:
        log_x = pos.size > 1 and pos.max() / max(np.percentile(pos, 1), 1e-300) > 100
    if x.size == 0:
        ax.text(0.5, 0.5, "no finite sample", ha="center", transform=ax.transAxes)
    elif log_x and pos.size:
        lo, hi = np.log10(pos.min()), np.log10(pos.max())
        ax.hist(pos, bins=np.logspace(lo, hi + 1e-9 + (hi == lo), 40))
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(mt.LogLocator(numticks=6))
    else:
        ax.hist(x, bins=40)
    if paper is not None:
        ax.axvline(paper, color="tab:green", ls="--", label=f"paper: {paper:g} {unit}")
    if bound is not None and bound_state == "held":
        ax.axvline(bound, color="r", label=f"{label} {bound:.3g} {unit}")
    elif bound is not None and bound_state is not None:
        ax.plot([], [], " ", label=f"{label}: {bound_state}, not drawn")
    if failed:
        ax.plot([], [], " ", label=f"{failed} failed samples (not finite) not shown")
    ax.set_ylabel("samples")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def write_report(out_dir: pathlib.Path):
    import datetime

    import matplotlib.pyplot as plt

    from exjax.report import Section, fig_to_img, page, table
    from exjax.tuning import TORQUE_LIMITS

    s = json.loads((out_dir / "summary.json").read_text())
    a = dict(np.load(out_dir / "samples.npz"))
    w = dict(np.load(out_dir / "worst.npz"))
    ok = a["finite"].astype(bool)
    n_fail = int((~ok).sum())
    st = bound_states(s)
    checks = [["containment (true state in its set)", s["containment"]["checks"], s["containment"]["violations"]],
              ["cost <= bound", s["cost"]["checks"], s["cost"]["violations"]],
              ["eta in Omega_eta", s["eta_bound"]["checks"], s["eta_bound"]["violations"]],
              *([["|a - qdd| within the mismatch bound M (premise of the structured and derived Omega_eta)",
                  s["eta_bound"]["checks"], s["eta_bound"]["mismatch_violations"]]]
                if s["eta_bound"].get("method") in ("derived", "structured") else []),
              *[[f"samples: {k.removeprefix('samples_').replace('_', ' ')}", s["samples"], v]
                for k, v in s.get("assumptions", {}).items() if premise_applies(k, s["config"])],
              ["containment while every earlier eta and all noise were in their bounds",
               s["containment"]["steps_with_assumptions_held"], s["containment"]["violations_while_assumptions_held"]],
              ["cost <= bound while the assumptions held", "-", s["cost"]["violations_while_assumptions_held"]]]
    sec = [Section("Checks", table(checks, ["check", "checks", "violations"]) + (
        "<p>Every check here can fail: each compares a simulated quantity with a bound computed before the "
        "sample ran. The last two rows test the set arithmetic itself: a violation there is a bug. Violations "
        "in the first rows with none in the last two mean a broken premise (eta outside Omega_eta, or noise "
        "beyond its bound), which voids the guarantee. Premises of other Omega_eta methods than this run's are not "
        "listed. "
        f"{s['empty_sets']} empty information sets (data contradicting the bounds).</p>"))]
    bnd = dict(np.load(out_dir / "bounds.npz")) if (out_dir / "bounds.npz").exists() else {}
    if s.get("tracking_bound_apriori_deg"):
        sec.append(Section("The a-priori guarantee against the worst found", (_apriori_section(s, st))))
    if s.get("omega_eta_ingredients") and "part_total" in bnd:
        sec.append(Section("Where Omega_eta's width comes from",
                           (_ingredients_section(s, bnd, a, ok, fig_to_img, table))))
    rows = [[j, f'{s["tracking_error_deg"][j]["max"]:.3f}', f'{s["tracking_error_deg"][j]["p99"]:.3f}',
             f'{s["tracking_error_deg"][j]["mean"]:.3f}', bound_cell(s["tracking_bound_deg"][j], st["set"]),
             PAPER_DEG[j]] for j in JOINTS]
    dig = s["digging_error"]
    sec.append(Section("Tracking error at the control steps against the posterior set bound", table(
        rows, ["joint", "max [deg]", "p99 [deg]", "mean [deg]", "set bound [deg]", "paper [deg]"]) + (
        "<p>Errors and the set bound (the largest e-extent of the information sets) at the 0.1 s control "
        "steps, over the finite samples. The set bound is a posterior bound at those instants only, not a bound on "
        "the error between them (see the plant-rate objectives below); it is shown as a number only where it "
        "held.</p>"
        f"<p>Digging error: max {dig['max_cm']:.2f} cm = {dig['max_percent']:.1f} % of the 0.34 m cut "
        "(paper: below 1.2 cm, 3.5 %).</p>")))
    if "objectives_random" in s:
        sec.append(Section("Objectives at the plant's rate", (_objectives_table(s))))
    lim = np.asarray(s["config"].get("torque_limit", [float("inf")] * 3), float)
    trows = [[j, f'{s["peak_torque_kNm"][j]:.0f}', f"{TORQUE_LIMITS[i] / 1e3:.0f}",
              f'{s["peak_torque_kNm"][j] / (TORQUE_LIMITS[i] / 1e3):.2f}',
              "off" if not np.isfinite(lim[i]) else f"{lim[i] / 1e3:.0f}"] for i, j in enumerate(JOINTS)]
    fig, ax = plt.subplots(figsize=(7, 2.8))
    pk = a["peak_tau"][ok] / 1e3
    log_tau = pk.size > 0 and pk.min() > 0 and pk.max() / pk.min() > 30
    bins = np.logspace(np.log10(pk.min()), np.log10(pk.max()) + 1e-9, 60) if log_tau else 40
    for i, j in enumerate(JOINTS):
        _ = ax.hist(pk[:, i], bins=bins, alpha=0.6, label=j, color=f"C{i}")
        ax.axvline(TORQUE_LIMITS[i] / 1e3, color=f"C{i}", ls="--", lw=1)
    if log_tau:
        ax.set_xscale("log")
    ax.set_xlabel("per-sample peak |tau| [kN m] (dashed: A22 reference limit)"), ax.set_ylabel("samples")
    ax.legend(fontsize=7)
    sec.append(Section("Peak torques against the limits", table(
        trows, ["joint", "peak |tau| [kN m]", "reference limit, A22 [kN m]", "peak / limit",
                "limit enforced in the loop [kN m]"]) + fig_to_img(fig, "peak torques") + (
        "<p>The reference limits are docs/assumptions.md A22 (a 20 t excavator's cylinder forces times their "
        "levers), used by the tuner's penalty; the loop saturates torque only where the configuration's "
        "torque_limit is set. A ratio above 1 is a torque no such machine delivers.</p>")))
    fig, axs = plt.subplots(1, 3, figsize=(11, 3))
    for i, j in enumerate(JOINTS):
        _hist(axs[i], np.rad2deg(a["max_e"][ok, i]), "deg", "set bound", paper=PAPER_DEG[j],
              bound=s["tracking_bound_deg"][j], bound_state=st["set"], failed=n_fail)
        axs[i].set_title(j), axs[i].set_xlabel("per-sample max |e| at the control steps [deg]")
    fig.tight_layout()
    sec.append(Section("Distributions", fig_to_img(fig, "error histograms")))
    fig, axs = plt.subplots(1, 2, figsize=(10, 3))
    if s["cost"]["max_realised_over_bound"] is not None:
        _hist(axs[0], a["max_cost_ratio"][ok], "", "bound (ratio 1)", bound=1.0, bound_state=st["cost"],
              failed=n_fail, log_x=True)
    else:
        axs[0].text(0.5, 0.5, "no cost bound (pd)", ha="center", transform=axs[0].transAxes)
    axs[0].set_xlabel("per-sample max realised cost / guaranteed bound")
    _hist(axs[1], 100 * a["max_tip_err"][ok], "cm", "", paper=1.2, failed=n_fail)
    axs[1].set_xlabel("per-sample max digging (tip-path) error [cm]")
    fig.tight_layout()
    sec.append(Section("Cost and digging error", fig_to_img(fig, "cost and digging histograms")))
    fig, axs = plt.subplots(1, 2, figsize=(10, 3))
    eb = np.rad2deg(a["max_e"][:, 2])
    top = float(np.nanmax(eb[ok])) if ok.any() else 1.0
    for k, (key, xl, sc) in enumerate((("kc_mean", "mean k_c along the cut [kN/m^2]", 1e-3),
                                       ("rho_mean", "mean rho_s along the cut [kg/m^3]", 1.0))):
        axs[k].scatter(a[key][ok] * sc, eb[ok], s=3, label="finite samples")
        if n_fail:
            axs[k].scatter(a[key][~ok] * sc, np.full(n_fail, top), marker="x", color="r", s=12,
                           label=f"failed ({n_fail}), drawn at the top")
        axs[k].set_xlabel(xl), axs[k].set_ylabel("bucket max |e| [deg]")
        axs[k].legend(fontsize=7)
    corr = [float(np.corrcoef(a[k][ok], a["max_e"][ok, 2])[0, 1]) if ok.sum() > 2 else float("nan")
            for k in ("kc_mean", "rho_mean")]
    fig.tight_layout()
    sec.append(Section("What drives the worst cases", fig_to_img(fig, "drivers") + (
        f"<p>Correlation with the bucket's max error (finite samples): mean k_c {corr[0]:+.2f}, mean rho_s "
        f"{corr[1]:+.2f}.</p>")))
    t = w["t"]
    fig, axs = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for i, j in enumerate(JOINTS):
        axs[i].plot(t, np.rad2deg(w["e"][:, i]), label="true e")
        if st["set"] == "held":
            axs[i].plot(t, np.rad2deg(w["track_bound"][:, i]), "r--", lw=0.8, label="set extent (held)")
            axs[i].plot(t, -np.rad2deg(w["track_bound"][:, i]), "r--", lw=0.8)
        axs[i].set_ylabel(f"{j} e [deg]")
    axs[-1].set_xlabel("time t [s]")
    axs[0].legend(fontsize=7), axs[0].set_title(f"worst sample #{int(w['worst_index'])} (bucket error)")
    sec.append(Section("Worst sample: traces", fig_to_img(fig, "worst sample traces")))
    if "tube_e" in bnd and "e_sub" in w and np.all(np.isfinite(bnd["tube_e"])) and bnd["tube_e"].max() > 0:
        fig, axs = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
        es = np.abs(w["e_sub"]).reshape(-1, 3)
        ts = np.arange(es.shape[0]) * (t[1] - t[0]) / w["e_sub"].shape[1]
        for i, j in enumerate(JOINTS):
            axs[i].semilogy(ts, np.rad2deg(es[:, i]) + 1e-6, lw=0.6, label="|e| at 1 ms, worst sample")
            tube_label = "a-priori tube" + ("" if st["tube"] == "held" else f" ({st['tube']})")
            axs[i].semilogy(ts, np.rad2deg(bnd["tube_e"][: es.shape[0], i]), "k", lw=1.2, label=tube_label)
            if st["set"] == "held":
                axs[i].semilogy(t, np.rad2deg(w["track_bound"][:, i]), "r.", ms=3, label="posterior set bound (0.1 s)")
            axs[i].set_ylabel(f"{j} |e| [deg]")
            axs[i].set_ylim(1e-3, None)
        axs[0].legend(fontsize=7, ncol=3)
        axs[-1].set_xlabel("time t [s]")
        sec.append(Section("Worst sample against the a-priori tube (log scale)", fig_to_img(fig, "tube")))
    if np.isfinite(w["set_support"]).all():
        sec.append(Section("Worst sample: information sets against the true state (cf. paper Fig. 7)",
                           (_fig7(w, bnd, t, fig_to_img))))
    sc = s["scenario"]
    if s["guarantee_held"]:
        scen = table([[s["samples"], sc["beta"], f'{sc["epsilon"]:.3g}'], [s["samples"], sc["beta_6"],
                                                                           f'{sc["epsilon_6"]:.3g}']],
                     ["N", "beta", "eps"]) + (
            "<p>With no violation in N independent samples, P(violation) &gt; eps has confidence at most beta. "
            "The set bounds are the guarantee, valid while the premises of the verdict hold.</p>")
    else:
        scen = ("<p>Not applicable: the scenario reading needs N samples with no violation, no failed "
                      "sample and every premise held; this run has not.</p>")
    sec.append(Section("Scenario reading", scen))
    tm = s["timing"]
    total = tm.get("analysis_s", tm.get("total_s")) or 0.0
    sec.append(Section("Timing", table([[tm["device"], f'{tm["compile_s"]:.1f}', f'{tm["run_s"]:.1f}',
                                         f'{tm["samples_per_s"]:.0f}', f"{total:.1f}"]],
                                       ["device", "compile [s]", "run [s]", "samples/s",
                                        "start to summary [s] (the console's 'analysis')"])))
    prov = dict(s.get("provenance") or {"note": "not recorded: this run predates the provenance block"})
    prov["page_generated"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    html_text = page("exjax worst-case analysis", sec, verdict=page_verdict(s), provenance=prov, config=s["config"])
    (out_dir / "report.html").write_text(html_text)


def _fig7(w, bnd, t, fig_to_img):
    """Paper Fig. 7: each joint's posterior set at the bucket's worst step, the true state marked,
    and said in words when it lies outside."""
    import matplotlib.pyplot as plt

    from exjax import sets

    k = int(np.nanargmax(np.abs(w["e"][:, 2])))
    tmpl = sets.Template(w["normals"], w["vertex_maps"])
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.4))
    outside = []
    has_tube = "tube_e" in bnd and np.isfinite(bnd["tube_e"]).all() and bnd["tube_e"].max() > 0
    for i, j in enumerate(JOINTS):
        v = np.asarray(sets.vertices(tmpl, w["set_support"][k, i]))
        v = np.vstack([v, v[:1]])
        axs[i].plot(np.rad2deg(v[:, 0]), np.rad2deg(v[:, 1]), label="Omega_r (posterior set)")
        axs[i].plot(np.rad2deg(w["e"][k, i]), np.rad2deg(w["e_dot"][k, i]), "rx", label="true state")
        out = "margin" in w and np.isfinite(w["margin"][k, i]) and w["margin"][k, i] < 0
        if out:
            outside.append(j)
        title = f"{j}, t = {t[k]:.1f} s" + (": true state OUTSIDE its set" if out else "")
        if has_tube:
            ns = w["e_sub"].shape[1] if "e_sub" in w else 1
            title += (f"\na-priori tube (beyond this view):\n|e| <= {np.rad2deg(bnd['tube_e'][k * ns, i]):.3g} deg, "
                      f"|e_dot| <= {np.rad2deg(bnd['tube_edot'][k * ns, i]):.3g} deg/s")
        axs[i].set_title(title, fontsize=8, color="r" if out else "k")
        axs[i].set_xlabel("e [deg]"), axs[i].set_ylabel("e_dot [deg/s]")
        axs[i].ticklabel_format(useOffset=False)
        axs[i].locator_params(nbins=4)
    axs[0].legend(fontsize=7)
    fig.tight_layout()
    words = (f'<p class="bad">The true state lies outside its information set at this step for: '
             f'{", ".join(outside)}.</p>' if outside else
             "<p>The true state lies inside its information set at this step for every joint.</p>")
    return (fig_to_img(fig, "information sets") + words
            + "<p>Omega_r: the posterior information set of each joint, the set of (e, e_dot) consistent with "
              "every measurement so far and the bounds on noise and disturbance (after the measurement at this "
              "control step), an R-function set drawn through its template vertices; the cross is the true "
              "state.</p>")


def main(argv=None):
    ap = Parser(prog="python -m studies.report", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=pathlib.Path, help="output folder of the run (holds summary.json)")
    args = ap.parse_args(argv)
    for f in ("summary.json", "samples.npz", "worst.npz"):
        if not (args.dir / f).exists():
            raise CliError(f"{args.dir / f} is missing: not a worst_case output folder")
    write_report(args.dir)
    print(f"wrote {args.dir / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
