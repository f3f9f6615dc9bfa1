"""The numbers of a worst-case run: per-sample premise masks, the verdict, tightness
ratios and summary.json (``summarise``); which bounds held, which objectives and premises
apply. No plotting: studies.report draws the page from what this module computes.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from exjax import disturbance as dist
from exjax.simulate import tube_defined as sim_tube_defined
from exjax.tube import apriori_factors
from studies._cli import JOINTS, OBJECTIVE_TEXT  # noqa: F401  (re-exported: the reports' tables)
from studies.metrics import CUT_DEPTH_M, has_torque_limits, paper_metrics, torque_facts


def _stats(x):
    return dict(max=float(np.max(x)), p99=float(np.percentile(x, 99)), mean=float(np.mean(x)))


def assumption_masks(a, cfg):
    """Per sample, each premise of the guarantee that it broke (name -> (N,) bool).

    The guarantee is conditional: soil inside the controller's ranges, the true arm
    equal to the nominal one, the noise inside its bound; for the envelope, the cut depth
    inside the one it assumed; for the derived Omega_eta, |a - qdd| <= M with the payload
    error, |a| and the payload inside the stated values M was built from; with a tube,
    |delta_a| inside the bound the tube rests on; with torque limits, the command inside
    them (Omega_eta and the tube assume the torque delivered as commanded)."""
    zero = np.zeros(a["finite"].shape, bool)
    (kc_lo, kc_hi), (r_lo, r_hi) = cfg.kc_range, cfg.rho_range
    masks = dict(
        samples_outside_soil_ranges=lambda: ((a["kc_min"] < kc_lo) | (a["kc_max"] > kc_hi) | (a["rho_min"] < r_lo)
                                             | (a["rho_max"] > r_hi)) if "kc_max" in a else zero,
        samples_with_arm_mismatch=lambda: np.any(np.abs(a["mass_scale"] - 1.0) > 1e-12, axis=-1),
        samples_noise_above_bound=lambda: a["noise_violations"] > 0 if "noise_violations" in a else zero,
        samples_payload_error_above_stated=lambda: (a["payload_error_violations"] > 0 if "payload_error_violations" in a
                                                    else a["max_payload_err"] > cfg.payload_error),
        samples_accel_above_stated=lambda: np.any(a["peak_accel"] > np.asarray(cfg.accel_bound), axis=-1),
        samples_mismatch_premise_failed=lambda: a["mismatch_violations"] > 0,
        samples_deeper_than_envelope=lambda: a["depth_violations"] > 0,
        samples_contact_above_failure=lambda: a["contact_violations"] > 0 if "contact_violations" in a else zero,
        samples_payload_above_cap=lambda: a["payload_cap_violations"] > 0,
        samples_observer_error_above_stated=lambda: np.any(a["max_observer_err"] > np.deg2rad(np.stack(
            [cfg.observer_angle_bound_deg, cfg.observer_rate_bound_deg])), axis=(-2, -1)),
        samples_delta_a_above_bound=lambda: a["da_violations"] > 0 if "da_violations" in a else zero,
        samples_torque_excess_above_stated=lambda: (np.any(a["torque_excess_periods"] > 0, axis=-1)
                                                    if "torque_excess_periods" in a else zero))
    # a premise that is not this configuration's (premise_applies, the one place that says
    # which) is broken by no sample
    c = dataclasses.asdict(cfg)
    return {k: (f() if premise_applies(k, c) else zero) for k, f in masks.items()}


def cost_floor_facts(a, sel, sets_on):
    """The cost's floor (``monitor.cost_floor``): the median over samples of each sample's median
    over steps and joints of the realised cost over the floor, which bounds from above what
    any interval Omega_eta holding 0 and the realised eta could reach; the bound over the
    floor; and the steps where the bound fell below the floor while eta was inside
    Omega_eta (a check that can fail). Absent for runs written before session 17 and without sets."""
    if not sets_on or "median_cost_floor_ratio" not in a:
        return {}
    return dict(median_realised_over_floor=float(np.nanmedian(a["median_cost_floor_ratio"][sel])),
                median_bound_over_floor=float(np.nanmedian(a["median_bound_over_floor"][sel])),
                floor_above_bound_steps=int(a["floor_above_bound"].sum()),
                floor_meaning="realised cost over the least bound any set of the paper's form could give with an "
                              "Omega_eta that at every instant is an interval holding 0 and this sample's own eta "
                              "(docs/estimator.md, the cost's floor): a median below 0.1 here means the target "
                              "median realised / bound >= 0.1 is out of reach for every such set")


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
           "every disturbance w_k inside B_d Omega_eta (every control step; "
           + ("the period's Omega_eta from the |a| it commanded, A60)" if cfg.eta_method == "structured"
              and cfg.controller != "pd" else "the stated Omega_eta)")]
    if cfg.eta_method in ("envelope", "derived", "structured") and cfg.controller != "pd":
        out.append("cut depth of the true and the estimated state within the envelope's (the plan's "
                   f"+- {cfg.eta_window} periods + {100 * cfg.eta_depth_margin:g} cm, every 1 ms substep)" + (", the "
                   "true one within its angle sample's bound (A63, every 1 ms substep)" if cfg.rate_strip else ""))
        if cfg.soil_contact == "elastic":
            out.append("the elastic contact's cutting force within k_c b h, |shear| <= 1 (every 1 ms substep)")
    if cfg.eta_method in ("derived", "structured") and cfg.controller != "pd":
        acc = ", ".join(f"{v:g}" for v in cfg.accel_bound)
        cap = dist.bucket_cap(cfg)
        pe = (f"{min(cfg.payload_error, cap):g} kg"
              + (" (rho_max x the bucket's volume)" if cap < cfg.payload_error else ""))
        pe += (f" and <= rho_max b {cfg.payload_speed_bound:g} m/s x the envelope depth's integral so far"
               if cfg.payload_speed_bound else "")
        if cfg.payload_error_affine:
            pe += " and <= {:g} x the true payload + {:g} kg (A68)".format(*cfg.payload_error_affine)
        m_txt = (("M' (the period's, from the |a| it commanded, A60" + (", the depths its samples allow, A63" if
                  cfg.rate_strip else "") + ", and the payload its model took, A70)")
                 if cfg.eta_method == "structured" else "M")
        m_txt += ("; where the soil estimate is its known shift, |a + s - qdd| <= M' and |a - qdd| <= M, A71"
                  if cfg.soil_shift else "")
        out.append(f"|a - qdd| <= {m_txt} (every integrator stage of every 1 ms substep), payload error <= {pe}, "
                   f"|a| <= ({acc}) rad/s^2 (every 1 ms substep, at its start; a is held over it)")
        out.append(f"payload <= {float(model.bounds.payload_cap):.0f} kg, the |D^-1| grid's cap (every control step; "
                   "the payload never decreases, so this covers the substeps)")
    if cfg.eta_method == "derived" and cfg.controller != "pd":
        rho = float(dist.contraction_factor(model, cfg))
        out.append(f"the friction fixed point contracts (rho = {rho:.3f} < 1, at build)")
    if cfg.eta_method == "structured" and cfg.controller != "pd":
        a0 = ", ".join(f"{v:g}" for v in cfg.observer_angle_bound_deg)
        a1 = ", ".join(f"{v:g}" for v in cfg.observer_rate_bound_deg)
        out.append(f"the inner observer's error within ({a0}) deg and ({a1}) deg/s (every 1 ms substep)")
    if has_tube:
        out.append("|e| and |e_dot| inside the a-priori tube (every 1 ms substep); |delta_a| inside the bound the tube "
                   "rests on (held there by the controller since session 11: this check cannot fail)")
    if has_torque_limits(cfg):
        lim = ", ".join(f"{v / 1e3:g}" for v in cfg.torque_limit)
        exc = ", ".join(f"{v / 1e3:g}" for v in cfg.torque_excess_bound)
        out.append(f"the commanded torque inside the limits ({lim}) kN m, so delivered unsaturated (every 1 ms substep)"
                   if not any(cfg.torque_excess_bound) else
                   f"the commanded torque within the limits ({lim}) kN m plus the excess Omega_eta covers ({exc}) kN m "
                   f"(every 1 ms substep)")
    return out


def describe_broken(x):
    names = dict(samples_outside_soil_ranges="soil outside the assumed ranges",
                 samples_with_arm_mismatch="true arm differs from the nominal",
                 samples_noise_above_bound="angle noise above its bound",
                 samples_payload_error_above_stated="payload error above the stated bound",
                 samples_accel_above_stated="|a| above the stated bound",
                 samples_mismatch_premise_failed="|a - qdd| above its bound",
                 samples_deeper_than_envelope="cut deeper than the envelope assumed (since session 19 also: than A63's "
                                              "sample bound)",
                 samples_contact_above_failure="the elastic contact's cutting force above k_c b h",
                 samples_payload_above_cap="payload above the |D^-1| grid's cap",
                 samples_delta_a_above_bound="|delta_a| above the a-priori tube's bound",
                 samples_observer_error_above_stated="inner observer's error above the stated bound",
                 samples_torque_excess_above_stated="torque command past limit + stated excess (saturation Omega_eta "
                                                    "does not cover)")
    return ", ".join(f"{names[k]}: {v}" for k, v in x.items() if k in names and v)


def intersample_counts(a, sel=None):
    """Per joint, the samples whose peak error at the 1 ms substeps exceeds the largest
    extent of their own posterior sets, which bound the error at the control steps only."""
    if "peak_e_sub" not in a:
        return None
    sel = np.ones(a["finite"].shape, bool) if sel is None else sel
    over = a["peak_e_sub"][sel] > a["track_bound"][sel]
    return dict(samples_1ms_peak_above_own_set_bound={j: int(over[:, i].sum()) for i, j in enumerate(JOINTS)},
                samples=int(sel.sum()), largest_1ms_peak_over_own_set_bound={
                    j: float(np.max(a["peak_e_sub"][sel, i] / a["track_bound"][sel, i])) for i, j in enumerate(JOINTS)})


def _has_tube(model):
    """Whether the model carries an a-priori tube (inf or zeros where none was computed)."""
    tube = np.asarray(model.bounds.tube_e)
    return bool(np.all(np.isfinite(tube)) and np.any(tube > 0))


def edot_ratio(halfwidth_max, edot_max):
    """{joint: edot_halfwidth_ratio} from the per-step maxima (n_steps, 3) (``tightness``); step 0 is the
    initial set."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return {j: float(np.nanmedian((halfwidth_max / edot_max)[1:, i])) for i, j in enumerate(JOINTS)}


def tightness(arrays, model, sources="random", stepmax=None):
    """Each bound over the worst found, per joint (MODEL.md: targets <= 3, <= 5, <= 3). arrays: one
    dict of per-sample reductions, or several (random, adversarial) whose finite samples are pooled;
    stepmax: their per-step maxima (``montecarlo.step_maxima``), one dict or a list.
    eta_halfwidth_ratio: median over control steps of Omega_eta's half-width over the largest |eta|
    of any sample in that period (_peak: largest half-width over largest |eta|); _sets (since
    session 17): the same for the estimator's Omega_eta per period (A60, A63), any sample's largest;
    edot_halfwidth_ratio: median over control steps of the largest e_dot half-width of any sample's
    Omega_r over the largest true |e_dot| at that step; apriori_ratio: the tube's largest |e| bound
    over the largest |e| at any substep (None without a tube), and its three exact factors."""
    parts = arrays if isinstance(arrays, (list, tuple)) else [arrays]
    ok = [p["finite"].astype(bool) for p in parts]
    from exjax.montecarlo import STEP_KEYS, step_maxima

    cat = {"peak_e_sub": np.concatenate([p["peak_e_sub"][o] for p, o in zip(parts, ok)])}
    sm = stepmax if stepmax is not None else [step_maxima(p) for p in parts]
    sm = sm if isinstance(sm, (list, tuple)) else [sm]
    cat.update({k: np.stack([x[k] for x in sm]) for k in STEP_KEYS if all(k in x for x in sm)})  # (sources, n, 3)
    hw = np.maximum(-np.asarray(model.bounds.eta_lo), np.asarray(model.bounds.eta_hi))  # (n, 3)
    sets_hw = [x["step_eta_halfwidth"] for x in sm if "step_eta_halfwidth" in x]  # runs since session 17 (A60)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta_step = hw / cat["step_eta"].max(axis=0)
        sets_step = np.max(sets_hw, axis=0) / cat["step_eta"].max(axis=0) if len(sets_hw) == len(sm) else None
    tube, has_tube, worst_e = np.asarray(model.bounds.tube_e), _has_tube(model), cat["peak_e_sub"].max(axis=0)
    out = dict(sources=sources, samples=int(sum(o.sum() for o in ok)),
               eta_halfwidth_ratio={}, eta_halfwidth_ratio_peak={}, edot_halfwidth_ratio={}, apriori_ratio={},
               targets=dict(eta_halfwidth_ratio=3, edot_halfwidth_ratio=5, apriori_ratio=3))
    for i, j in enumerate(JOINTS):
        out["eta_halfwidth_ratio"][j] = float(np.nanmedian(eta_step[:, i]))
        out["eta_halfwidth_ratio_peak"][j] = float(hw[:, i].max() / cat["step_eta"][:, :, i].max())
        out["apriori_ratio"][j] = float(tube[:, i].max() / worst_e[i]) if has_tube else None
    if has_tube:  # the a-priori ratio's three exact factors (studies.tube_budget)
        out["apriori_ratio_factors"] = {j: apriori_factors(float(tube[:, i].max()), float(hw[:, i].max()), float(
            model.ctrl.gains.kp[i]), out["apriori_ratio"][j], out["eta_halfwidth_ratio_peak"][j])
            for i, j in enumerate(JOINTS)}
    out["edot_halfwidth_ratio"] = edot_ratio(cat["step_edot_halfwidth"].max(axis=0), cat["step_edot"].max(axis=0))
    if sets_step is not None:  # the estimator's Omega_eta per period (A60): the largest of any sample at the step
        out["eta_halfwidth_ratio_sets"] = {j: float(np.nanmedian(sets_step[:, i])) for i, j in enumerate(JOINTS)}
    return out


def summarise(a, cfg, args, model, timing, stepmax=None):
    """summary.json contents from the per-sample arrays."""
    from exjax.montecarlo import scenario_epsilon

    n = int(a["index"].shape[0])
    ok = a["finite"].astype(bool)
    failed = int((~ok).sum())
    steps = int(model.bounds.eta_lo.shape[0])
    sets_on = cfg.controller != "pd"
    sel = ok if ok.any() else np.ones_like(ok)
    track = {j: _stats(np.rad2deg(a["max_e"][sel, i])) for i, j in enumerate(JOINTS)}
    bound = {j: (float(np.rad2deg(np.nanmax(a["track_bound"][sel, i]))) if sets_on else None)
             for i, j in enumerate(JOINTS)}
    checks = n * steps * 3
    cont_v = int(a["containment_violations"].sum()) if sets_on else 0
    cost_v = int(a["cost_violations"].sum()) if sets_on else 0
    eta_v = int(a["eta_violations"].sum()) if sets_on else 0
    tube = np.asarray(model.bounds.tube_e)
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
        verdict = (f"guarantee NOT held: {found}, {failed} failed samples" + (f"; assumptions broken in {n_broken} "
                   f"samples ({describe_broken(assumptions)})" if n_broken else ""))
    tube_facts = None
    if has_tube:
        r = a["max_tube_ratio"][sel]  # (N, 2, 3)
        tube_facts = dict(max_e_over_tube={j: float(r[:, 0, i].max()) for i, j in enumerate(JOINTS)},
                          max_edot_over_tube={j: float(r[:, 1, i].max()) for i, j in enumerate(JOINTS)},
                          max_e_over_tube_after_first_period={
                              j: float(a["max_tube_ratio_after"][sel][:, 0, i].max()) for i, j in enumerate(JOINTS)},
                          samples_outside_tube=tube_v, delta_a_bound_violations=da_v,
                          delta_a_clipped_at_bound=True,  # A51: the controller holds it there
                          meaning="a-priori bounds on |e| and |e_dot| at every 1 ms instant, from the initial set, "
                                  "the mismatch bound M and the noise bound (exjax.tube); a ratio above 1 is a "
                                  "sample outside its tube; in the first period the tube is the initial set, which the "
                                  "sampler fills. Conditional on every stated premise (checked per sample, "
                                  "'assumptions'): stated premises can be broken by inputs inside the ranges (on the "
                                  "two-rate default, searches broke the observer-error and |a| ones, "
                                  "docs/assumptions.md A69), so it is not a bound over every admissible input")
    return dict(
        samples=n, seed=args.seed, controller=cfg.controller, structure=cfg.structure, dtype=args.dtype,
        verdict=verdict, guarantee_held=bool(held), violations_found=bool(sets_on and not clean),
        assumptions=assumptions, checked=checked if sets_on else [],
        tracking_error_deg=track, tracking_bound_deg=bound,
        digging_error=dict(max_cm=float(100 * a["max_tip_err"][sel].max()),
                           max_percent=float(100 * a["max_tip_err"][sel].max() / CUT_DEPTH_M)),
        tracking_bound_apriori_deg=apriori,
        apriori_tube=("established" if has_tube else "did not settle: delta_a's bound has no fixed point for these "
                      "gains, so there is no a-priori bound" if sets_on and sim_tube_defined(cfg) else "not defined"),
        tightness=tightness(a, model, stepmax=stepmax) if sets_on else None,
        tube=tube_facts,
        cost=dict(max_realised_over_bound=float(np.nanmax(a["max_cost_ratio"][sel])) if sets_on else None,
                  median_realised_over_bound=float(np.nanmedian(a["median_cost_ratio"][sel])) if sets_on else None,
                  **cost_floor_facts(a, sel, sets_on),
                  violations=cost_v, checks=checks if sets_on else 0,
                  violations_while_assumptions_held=int(a["cost_violations_premise"].sum()) if sets_on else 0),
        containment=dict(checks=checks if sets_on else 0, violations=cont_v,
                         violations_while_assumptions_held=(
                             int(a["containment_violations_premise"].sum()) if sets_on else 0),
                         steps_with_assumptions_held=int(a["premise_steps"].sum()) * 3 if sets_on else 0),
        eta_bound=dict(checks=checks if sets_on else 0, violations=eta_v, method=cfg.eta_method,
                       mismatch_violations=int(a["mismatch_violations"].sum()) if sets_on else 0,
                       max_payload_error_kg=float(a["max_payload_err"][sel].max()),
                       max_cut_depth_m=float(a["max_depth"][sel].max()),
                       envelope_depth_m=float(np.max(model.bounds.depth_bound))
                       if np.isfinite(np.max(model.bounds.depth_bound)) else None,
                       peak_commanded_accel=[float(v) for v in a["peak_accel"][sel].max(axis=0)]),
        empty_sets=int(a["empty_sets"].sum()),
        failed_samples=failed,
        peak_torque_kNm={j: float(a["peak_tau"][sel, i].max() / 1e3) for i, j in enumerate(JOINTS)},
        torque=torque_facts(a, sel, cfg),
        paper_metrics=paper_metrics(a, sel, cfg),
        intersample=intersample_counts(a, sel) if sets_on else None,
        scenario=dict(beta=1e-3, epsilon=scenario_epsilon(n, 1e-3), beta_6=1e-6, epsilon_6=scenario_epsilon(n, 1e-6)),
        tail_statistics=tail_statistics(a, sets_on, has_tube, assumptions),
        timing=timing,
        config=dataclasses.asdict(cfg),
    )


def objective_na(k, s):
    """Why an objective means nothing for this run (None where it applies)."""
    cfg = s["config"]
    if k == "tube" and not s.get("tube"):
        return "n/a (no a-priori tube)"
    if k == "observer" and cfg["structure"] != "two_rate":
        return "n/a (no inner observer)"
    if ((k in ("premise", "payload") or k.startswith("premise_"))
            and (cfg["eta_method"] not in ("derived", "structured") or cfg["controller"] == "pd")):
        return f"n/a (the {cfg['eta_method']} Omega_eta states no such premises)"
    if k in ("containment", "eta", "cost", "eta_profile") and cfg["controller"] == "pd":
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
    if name == "samples_contact_above_failure":
        return sets_on and m in ("envelope", "derived", "structured") and cfg.get("soil_contact") == "elastic"
    if name == "samples_observer_error_above_stated":
        return sets_on and m == "structured"
    if name == "samples_delta_a_above_bound":
        return sets_on and cfg["structure"] == "two_rate" and m in ("derived", "structured")
    if name == "samples_torque_excess_above_stated":
        return sets_on and has_torque_limits(cfg)
    return True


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


def tail_statistics(a, sets_on, has_tube, assumptions):
    """Clopper-Pearson upper bounds on the probability of each violation kind per sample, and
    a GEV estimate of each joint's 1-in-10^6 peak error at 1 ms (exjax.stats)."""
    from exjax import stats as xs

    n = int(a["finite"].shape[0])
    ok = a["finite"].astype(bool)
    counts = dict(failed=int((~ok).sum()))
    if sets_on:
        counts.update(containment=int((a["containment_violations"] > 0).sum()),
                      cost=int((a["cost_violations"] > 0).sum()), eta=int((a["eta_violations"] > 0).sum()),
                      premise_broken=int(assumptions["samples_any_broken"]))
    if has_tube:
        counts["tube"] = int((a["max_tube_ratio"].max(axis=(-2, -1)) > 1 + 1e-9).sum())
    gev = ({j: xs.gev_tail(np.rad2deg(a["peak_e_sub"][ok, i])) for i, j in enumerate(JOINTS)}
           if "peak_e_sub" in a else {})
    return dict(samples=n, violation_bounds=xs.violation_bounds(counts, n), gev_peak_error_deg=gev,
                meaning="p_upper: Clopper-Pearson one-sided upper bound on the per-sample probability at "
                        "confidence 1 - beta (k = 0: the scenario epsilon); gev: an estimate from a fitted "
                        "extreme-value model, never a guarantee")
