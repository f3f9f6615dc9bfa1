"""The worst-case page's sections and figures (studies.report puts them in order)."""
from __future__ import annotations

import numpy as np

from exjax.report import PAPER_DEG
from studies.summary import JOINTS, OBJECTIVE_TEXT, bound_cell, objective_na

def objectives_table(s):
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
        objs = adv.get("objectives", [adv["objective"]])
        wn = adv.get("per_objective", {}).get("worst_noise")
        searched = [o for o in objs if o != "worst_noise"]
        how = (f"{adv['k'] - (wn['k'] if wn else 0)} were searched by gradient ascent on <b>{', '.join(searched)}</b> "
               f"from the {adv.get('k_per_objective', adv['k'])} worst random samples of "
               f"{'each' if len(searched) > 1 else 'it'}" if searched else "")
        if wn:
            how += ((", and " if how else "") + f"{wn['k']} were <b>constructed</b> (worst_noise, exjax.worst_noise): "
                    f"on the sample worst at each control step's |eta| and |e_dot| and at the largest |e| "
                    f"({wn['targets']}), the angle noise replaced over the "
                    f"{max(wn.get('window_s', {'': float('nan')}).values()):.1f} s before the "
                    "target by the +-N sign pattern of the quantity's "
                    "impulse response, the most any noise inside its bound can add there")
        text += (f"<p>Of the {adv['k']} adversarial realisations, {how} ({adv['sims_used']:.0f} "
                 f"simulation-equivalents, a gradient counting {adv['grad_cost_sims']:.1f}). They are not "
                 f"independent draws: the scenario epsilon below covers the random samples only. Among them: "
                 f"{adv['containment_violations']} containment, {adv['cost_violations']} cost and "
                 f"{adv['eta_violations']} eta-bound violations, {adv['failed_samples']} failed samples.</p>"
                 + (f"<p class=\"bad\">{adv['warning']}</p>" if adv.get("warning") else ""))
    return text + table(rows, head)


def _factors_text(t) -> str:
    """The a-priori ratio's three exact factors (summary ``tightness.apriori_ratio_factors``)."""
    f = t.get("apriori_ratio_factors")
    if not f:
        return ""
    parts = "; ".join(f"{j} {t['apriori_ratio'][j]:.3g} = {f[j]['tube_step']:.4f} x "
                      f"{f[j]['eta_halfwidth_ratio_peak']:.3g} x {f[j]['realised_eta_over_kp_e']:.3g}" for j in JOINTS)
    return ("<p>Where the a-priori ratio comes from, exactly: the tube's peak over Omega_eta's largest half-width / Kp "
            "(what the tube's own step adds) x Omega_eta's peak ratio x the largest |eta| found over Kp x the worst "
            f"|e| found (the realised eta's peak not held long enough to make that error): {parts}. A first factor "
            "near 1 means the tube is Omega_eta's peak over Kp: it tightens only with Omega_eta's peak, or with an "
            "Omega_eta shaped in time like the samples' envelope (<code>python -m studies.tube_budget --run DIR</code> "
            "splits the tube into its inputs' parts; docs/estimator.md, the a-priori tube).</p>")


def _premises_held_text(th):
    """The tightness over the realisations that kept every premise, where some broke one."""
    if not th:
        return ""
    parts = "; ".join(f"{k} " + " / ".join(f"{th[k][j]:.3g}" for j in JOINTS)
                      for k in ("apriori_ratio", "eta_halfwidth_ratio", "eta_halfwidth_ratio_sets",
                                "edot_halfwidth_ratio")
                      if all(th.get(k, {}).get(j) is not None for j in JOINTS))
    return ("<p>Some searched realisations broke a premise, and the bounds are not claimed for them; over the "
            f"random samples and the searched ones that kept every premise (boom / stick / bucket): {parts}.</p>")


def apriori_section(s, st):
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
    targets = {**t.get("targets", {}), "eta_halfwidth_ratio_sets": t.get("targets", {}).get("eta_halfwidth_ratio", "-")}
    t0 = s.get("tightness_without_worst_noise") or {}  # in brackets: the searched realisations alone

    def cell(k, j):
        if t.get(k, {}).get(j) is None:
            return "-"
        return f"{t[k][j]:.2f}" + (f" ({t0[k][j]:.2f})" if t0.get(k, {}).get(j) is not None else "")

    trows = [[k, *(cell(k, j) for j in JOINTS), targets.get(k, "-")]
             for k in ("eta_halfwidth_ratio", "eta_halfwidth_ratio_peak", "eta_halfwidth_ratio_sets",
                       "edot_halfwidth_ratio", "apriori_ratio")
             if k in t]
    c = s["cost"]
    word = st["tube"] or "-"
    return (table(rows, ["joint", "a-priori bound [deg]", "worst random, 1 ms [deg]", "worst adversarial [deg]",
                         "bound / worst", "posterior set bound, 0.1 s [deg]", "paper [deg]"])
            + f"<p>The a-priori bound ({word}; samples outside the tube "
              f"{s['tube']['samples_outside_tube'] if s.get('tube') else '-'}) is known before any sample runs: "
              "the largest |e| the tube allows over the dig, whatever the soil within its ranges and the noise within "
              "its bound, as long as the premises listed in the verdict hold (each is checked at every 1 ms substep). "
              "Those premises are stated, not derived, and inputs inside the ranges can break them (on the two-rate "
              "default, searches broke the observer-error and |a| ones, docs/assumptions.md A69): the bound is not "
              "claimed for such inputs. "
              "The posterior set bound is the e-extent of the information set after each measurement, at the "
              "control steps only.</p>"
            + f"<p>Tightness ({t.get('sources', 'random')} samples): each bound over the worst found; a large ratio "
              "is a defect, whatever the verdict."
            + (" In brackets: random and the first round's searches from random samples only (no constructed noise)."
               if t0 else "")
            + "</p>"
            + table(trows, ["ratio", *JOINTS, "target"])
            + _premises_held_text(s.get("tightness_premises_held"))
            + ("<p>eta_halfwidth_ratio: the a-priori Omega_eta (delta_a's min-max, the cost bound and the tube use "
               "it); eta_halfwidth_ratio_sets: the Omega_eta the estimator's sets used in each period, narrowed by the "
               "acceleration the controller commanded (A60), the widest of any sample; both the median over control "
               "steps of the half-width over the largest |eta| of any sample in that period.</p>"
               if "eta_halfwidth_ratio_sets" in t else "")
            + _factors_text(t)
            + ("<p>The sets also take each period's 1 ms angle samples: every prediction is cut by the interval of "
               "e_dot that they and the commanded accelerations give (A61"
               + (", and by one slab in (e, e_dot) per chosen sample, A62"
                  if s.get("config", {}).get("sample_slabs") else "")
               + ("; and the period's Omega_eta takes its soil part at the depths the samples allow, A63"
                  if "A63" in str(s.get("checked", "")) else "")  # runs since session 19
               + (", and its payload part at the payload the controller's model used, A70"
                  if "A70" in str(s.get("checked", "")) else "")  # runs since session 30
               + (", and, where tighter, the computed torque's own soil estimate as a known shift in place of "
                  "its part (A71)" if s.get("config", {}).get("soil_shift") else "")
               + "; docs/estimator.md, the period's angle samples).</p>"
               if s.get("config", {}).get("rate_strip") else "")
            + "<p>Realised cost over its guaranteed bound: median "
              f"{c.get('median_realised_over_bound', float('nan')):.2g}, "
              f"max {c['max_realised_over_bound']:.2g} (target: median at least 0.1)."
            + (f" An oracle's floor: realised cost over the least bound a set of this form could give if its "
               f"Omega_eta knew each sample's own eta (an interval holding 0 and eta at every instant): median "
               f"{c['median_realised_over_floor']:.2g}; our bound over that floor: median "
               f"{c['median_bound_over_floor']:.3g}; steps with our bound below it "
               f"{c['floor_above_bound_steps']} (a check that can fail). A set fixed before the samples must hold "
               f"every sample's eta: <code>python -m studies.cost_floor</code> measures that floor (docs/estimator.md, "
               f"the cost's floor)."
               if "median_realised_over_floor" in c else "")
            + "</p>")


def ingredients_section(s, bnd, a, ok, fig_to_img, table):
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
        if "stepmax_step_eta_halfwidth" in bnd:  # the estimator's Omega_eta per period (A60, since session 17)
            axs[i].semilogy(tt, bnd["stepmax_step_eta_halfwidth"][:, i], "--", color="tab:pink", lw=1.5,
                            label="total, the sets' (A60), widest sample")
        if realised is not None:
            axs[i].semilogy(tt, realised[:, i], "k.", ms=3, label="realised |eta|, max")
        axs[i].set_title(j), axs[i].set_xlabel("time t [s]")
        axs[i].set_ylim(1e-1, None)
    axs[0].set_ylabel("per period [rad/s^2]")
    axs[0].legend(fontsize=6)
    fig.tight_layout()
    return (table(rows, ["part of Omega_eta's half-width (max over the dig) [rad/s^2]", *JOINTS]) + fig_to_img(fig)
            + "<p>Each line is one part of the a-priori bound per control period; the parts add up to the "
              "half-width (total), which delta_a's min-max, the cost bound and the a-priori tube use. Dashed (runs "
              "since session 17): the half-width the estimator's sets used in that period, narrowed by the "
              "acceleration the controller commanded (A60), the widest of any sample. Dots: the largest |eta| of "
              "any sample in that period. docs/estimator.md explains each part; python -m studies.ingredients "
              "splits the realised mismatch the same way.</p>")


def histogram(ax, x, unit, label, paper=None, bound=None, bound_state=None, failed=0, log_x=None):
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


def fig7_section(w, bnd, t, fig_to_img):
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


def tail_section(s, a, ok, fig_to_img, table):
    """Clopper-Pearson bounds beside the scenario epsilon, and the GEV tail with its QQ plot."""
    import matplotlib.pyplot as plt

    from exjax import stats as xs

    t = s["tail_statistics"]
    rows = [[kind, v["violating_samples"], t["samples"], f'{v["p_upper_beta_0.001"]:.3g}',
             f'{v["p_upper_beta_1e-06"]:.3g}'] for kind, v in t["violation_bounds"].items()]
    body = table(rows, ["violation kind (per sample)", "samples with it", "N", "P upper, beta = 1e-3",
                        "P upper, beta = 1e-6"])
    body += (f"<p>Clopper-Pearson one-sided upper bounds on the probability that a sample shows each kind, "
             f"at confidence 1 - beta; with none found they equal the scenario epsilon "
             f"({s['scenario']['epsilon']:.3g} at beta = 1e-3). They cover the random samples only.</p>")
    gev = {j: g for j, g in t.get("gev_peak_error_deg", {}).items() if "level" in g}
    if gev:
        grows = [[j, f'{g["xi"]:+.3f}', f'{g["level"]:.3g}',
                  f'{g["level_ci"][0]:.3g} - {g["level_ci"][1]:.3g}', f'{g["observed_max"]:.3g}', g["samples"]]
                 for j, g in gev.items()]
        body += table(grows, ["joint", "GEV shape xi (= -c of SciPy)", "estimated 1-in-10^6 peak |e| [deg]",
                              f"{int(100 * next(iter(gev.values()))['ci_conf'])} % bootstrap interval [deg]",
                              "largest observed [deg]", "finite samples"])
        fig, axs = plt.subplots(1, len(gev), figsize=(11, 3.2))
        axs = np.atleast_1d(axs)
        for ax, (j, g) in zip(axs, gev.items()):
            i = JOINTS.index(j)
            th, em = xs.qq_points(np.rad2deg(a["peak_e_sub"][ok, i]), g)
            ax.plot(th, em, ".", ms=2)
            lim = [min(th.min(), em.min()), max(th.max(), em.max())]
            ax.plot(lim, lim, "k--", lw=0.8, label="y = x")
            ax.set_title(f"{j}: xi = {g['xi']:+.3f}"), ax.set_xlabel("fitted GEV quantile [deg]")
            b = g.get("block", 1)
            ax.set_ylabel("observed per-sample peak |e| [deg]" if b == 1 else
                          f"max of {b} samples' peak |e| [deg]")
            ax.legend(fontsize=7)
        fig.tight_layout()
        body += fig_to_img(fig, "GEV QQ plots") + (
            "<p>A GEV fit of the per-sample peak errors at 1 ms (finite samples; beyond 10^4 samples, of the "
            "maxima of blocks of consecutive samples, read back per sample) and the level a sample "
            "exceeds with probability 1e-6 under that fit: <b>an estimate, not a guarantee</b>; the interval "
            "resamples the maxima (bootstrap), not the model. xi &lt; 0: a bounded tail. Points off the line "
            "in the QQ plot's top end mean the fit misjudges the tail; the boom's peak is mostly its sampled "
            f"initial error, capped at {s['config']['init_e_deg']:g} deg, a hard limit no GEV fit "
            "represents.</p>")
    return body


def paper_metrics_section(s, table):
    """The paper's accuracy figures beside each reading of them (A50): joint errors and the
    digging error, max and p99, the initial condition stated."""
    pm = s.get("paper_metrics")
    if not pm:
        return "<p>This run was saved before the paper's metrics were recorded; rerun it to see them.</p>"
    p = pm["paper"]

    def cell(v, lim):
        return f'{v:.3g}' + ("" if v <= lim else "*")

    rows = [["paper (Gurko et al. 2015)", *(f"< {p[j]:g}" for j in JOINTS),
             "Fig. 6, the true state, every instant shown"]]
    for name, m in pm["joint_error_deg"].items():
        rows.append([name.replace("_", " "), *(f'{cell(m[j]["max"], p[j])} (p99 {m[j]["p99"]:.3g})' for j in JOINTS),
                     m["meaning"]])
    drows = [["paper (Gurko et al. 2015)", f"< {p['digging_cm']:g}", f"< {p['digging_percent']:g}", "Fig. 8"]]
    for name, m in pm["digging"].items():
        drows.append([name.replace("_", " "), f'{cell(m["cm"]["max"], p["digging_cm"])} (p99 {m["cm"]["p99"]:.3g})',
                      f'{m["percent_of_cut"]["max"]:.3g} (p99 {m["percent_of_cut"]["p99"]:.3g})', m["meaning"]])
    return (f"<p>Initial error: {pm['initial_error']}. * marks a figure above the paper's. The paper gives no "
            "definitions; docs/assumptions.md A50 says what each reading assumes. The percentages are of the "
            f"{100 * pm['cut_depth_m']:.0f} cm cut depth, which 1.2 cm = 3.5 % implies.</p>"
            + table(rows, ["reading", "boom [deg]", "stick [deg]", "bucket [deg]", "definition"])
            + table(drows, ["digging error", "max [cm]", "max [% of the cut]", "definition"]))
