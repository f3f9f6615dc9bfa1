"""Remake a worst-case report from its saved results, without rerunning.

    python -m studies.report DIR

The page's order and verdict; its numbers come from studies.summary, its sections and
figures from studies.report_parts.
"""
from __future__ import annotations

import json
import pathlib

import numpy as np

from exjax.report import PAPER_DEG
from studies import _store
from studies._cli import CliError, Parser, run_cli
from studies.report_parts import (apriori_section, fig7_section, histogram, ingredients_section, objectives_table,
                                  paper_metrics_section, tail_section)
from studies.summary import JOINTS, bound_cell, bound_states, premise_applies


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
    ic = s.get("integration_check")
    if ic:  # said once, on a line of its own below
        text = text.replace("; " + ic["remark"], "")
    if "; checked and inside their ranges: " in text:
        text = text.split("; checked and inside their ranges: ")[0] + "."
    lead, _, rest = text.partition(": ")
    if rest and head.lower().startswith(lead.lower()):  # the headline says it already
        text = rest[0].upper() + rest[1:]
    elif s["controller"] == "pd":  # "no guarantee claimed (...)": the headline, word for word
        text = None
    if text and not text.endswith("."):
        text += "."  # a sentence, as the other lines of the box
    worst = {j: s["tracking_error_deg"][j]["max"] for j in JOINTS}
    n_wn = (adv or {}).get("per_objective", {}).get("worst_noise", {}).get("k", 0)
    n_s = (adv or {}).get("k", 0) - n_wn
    plural = "s" if (n_s + n_wn) != 1 else ""
    searched = ("" if not adv else f" and {n_s} searched realisation{plural}" if not n_wn
                else f", {n_s} searched and {n_wn} constructed (worst_noise) realisation{plural}")
    details = [text] * bool(text) + [
        f"{s['samples']} random samples (seed {s['seed']}, controller {s['controller']}, structure "
        f"{s['structure']}){searched}; "
        f"{s['failed_samples']} failed (NaN or diverged) samples: counted, marked in the plots, never dropped.",
        paper_accuracy(worst, s["digging_error"]["max_cm"], "worst of the random samples at the control steps")]
    if str(s.get("apriori_tube", "")).startswith("did not settle"):
        details.append(f"A-priori tube: it {s['apriori_tube']}.")
    if s.get("integration_check"):
        details.append(s["integration_check"]["remark"][0].upper() + s["integration_check"]["remark"][1:] + ".")
    if max(worst.values()) > 180:
        details.append(f"Errors up to {max(worst.values()):.0f} deg: the arm was lost (the joints wound past half a "
                       "turn); these are not tracking errors of a working loop.")
    return Verdict(head, status, details, s.get("checked", []), GUARANTEE_MEANING)


def integration_section(ic, table):
    """The worst samples re-run with the plant at a tenth of its step (A47)."""
    rows = []
    for name, f in ic["figures"].items():
        unit = "cm" if name == "digging_cm" else "deg"
        rows.append([name.replace("_cm", ""), ", ".join(map(str, f["samples"])), f'{f["run_max"]:.3f} {unit}',
                     f'{f["fine_max"]:.3f} {unit}', f'{f["max_abs_dev"]:.3f} {unit}', f'{f["tol"]:.3g} {unit}',
                     "yes" if f["agree"] else "<b>NO</b>"])
    return table(rows, ["figure", "samples re-run (index)", f"their max, {ic['plant']}",
                        f"their max, {ic['reference']}", "largest per-sample change", "tolerance",
                        "maxima agree"]) + (
        "<p>The headline figures are maxima over samples, and a maximum picks out the samples where the "
        "integrator errs upward (A47). The run's worst samples are therefore re-run here with the plant at a tenth "
        "of its step. The check can fail. It cannot find a sample that only the finer step would put on top.</p>")


def by_construction(name, cfg):
    """Whether a premise row holds by construction: the sampler draws inside that range."""
    return {"samples_outside_soil_ranges": cfg.get("sample_range_scale", 1.0) <= 1.0,
            "samples_with_arm_mismatch": cfg.get("mass_mismatch", 0.0) == 0.0,
            "samples_noise_above_bound": cfg.get("noise_sample_scale", 1.0) <= 1.0}.get(name, False)


def torque_section(s, a, ok, plt, fig_to_img, table):
    """Per joint: the delivered and the commanded peak torque against the limit, and the
    samples whose command passed it; the per-sample peaks' histogram."""
    from exjax.config import EXCAVATOR_TORQUE_LIMITS

    t = s.get("torque")
    enforced = bool(t and t["enforced"])
    lim = np.asarray([t["limit_kNm"][j] for j in JOINTS]) if t else np.asarray(EXCAVATOR_TORQUE_LIMITS) / 1e3
    covered = t.get("samples_over_limit_plus_covered") if t else None
    rows = [[j, f'{s["peak_torque_kNm"][j]:.0f}', f'{t["peak_commanded_kNm"][j]:.0f}' if t else "-",
             f"{lim[i]:.0f}", f'{s["peak_torque_kNm"][j] / lim[i]:.2f}', t["samples_over_limit"][j] if t else "-",
             *([f'{t["excess_covered_kNm"][j]:.0f}', covered[j]] if covered else [])]
            for i, j in enumerate(JOINTS)]
    key = "peak_tau_cmd" if "peak_tau_cmd" in a else "peak_tau"
    pk = a[key][ok] / 1e3
    fig, ax = plt.subplots(figsize=(7, 2.8))
    log_tau = pk.size > 0 and pk.min() > 0 and pk.max() / pk.min() > 30
    bins = np.logspace(np.log10(pk.min()), np.log10(pk.max()) + 1e-9, 60) if log_tau else 40
    for i, j in enumerate(JOINTS):
        _ = ax.hist(pk[:, i], bins=bins, alpha=0.6, label=j, color=f"C{i}")
        ax.axvline(lim[i], color=f"C{i}", ls="--", lw=1)
    if log_tau:
        ax.set_xscale("log")
    what = "commanded" if key == "peak_tau_cmd" else "delivered"
    ax.set_xlabel(f"per-sample peak {what} |tau| [kN m] (dashed: the limit)"), ax.set_ylabel("samples")
    ax.legend(fontsize=7)
    over = "command past the limit" + (" (saturated)" if enforced else " (would have saturated)")
    head = ["joint", "peak delivered [kN m]", "peak commanded [kN m]",
            "limit [kN m]" + (", enforced" if enforced else ", reference, not enforced"), "delivered / limit",
            f"samples: {over}", *(["excess Omega_eta covers [kN m]", "samples past limit + covered excess (premise "
                                   "broke)"] if covered else [])]
    return table(rows, head) + fig_to_img(fig, "peak torques") + (
        "<p>The limits are docs/assumptions.md A49: a 20-25 t excavator's boom cylinders at their relief pressure "
        "on an assumed lever, and published stick and bucket breakout forces at this arm's radii. "
        + ("The loop saturates the command at them. Omega_eta and the a-priori tube cover the saturation up to a "
           "stated excess over the limit (torque_excess_bound, through |D^-1| times it; 0: none), so a sample whose "
           "command passed limit + excess is counted as a broken premise in the verdict." if enforced else
           "This run does not enforce them (torque_limit off): a ratio above 1 is a torque no such machine "
           "delivers, and the last column counts the samples that would have saturated.")
        + ("" if t else " (A run saved before the commanded torque was recorded shows the delivered one only.)")
        + "</p>")


def write_report(out_dir: pathlib.Path):
    import datetime

    import matplotlib.pyplot as plt

    from exjax.report import Section, fig_to_img, page, table

    s = json.loads((out_dir / "summary.json").read_text())
    a = _store.load_samples(out_dir)
    w = dict(np.load(out_dir / "worst.npz"))
    ok = a["finite"].astype(bool)
    n_fail = int((~ok).sum())
    st = bound_states(s)
    checks = [["containment (true state in its set)", s["containment"]["checks"], s["containment"]["violations"]],
              ["cost <= bound", s["cost"]["checks"], s["cost"]["violations"]],
              ["eta in Omega_eta", s["eta_bound"]["checks"], s["eta_bound"]["violations"]],
              *([["|a - qdd| within the mismatch bound M at every integrator stage of every 1 ms substep (premise of "
                  "the structured and derived Omega_eta; since session 18 the period's M' of A60, which A61's e_dot "
                  "cut rests on; since session 19 narrowed by A63; checks: per period and joint)",
                  s["eta_bound"]["checks"], s["eta_bound"]["mismatch_violations"]]]
                if s["eta_bound"].get("method") in ("derived", "structured") else []),
              *[[f"samples: {k.removeprefix('samples_').replace('_', ' ')}" + (
                  " (cannot fail here: the sampler draws inside the assumed range)" if by_construction(k, s["config"])
                  else " (cannot fail here: the controller clips delta_a at it, A51)"
                  if k == "samples_delta_a_above_bound" and (s.get("tube") or {}).get("delta_a_clipped_at_bound")
                  else " (holds by the contact's construction; only the integrator can break it, A58)"
                  if k == "samples_contact_above_failure" else ""),
                 s["samples"], v]
                for k, v in s.get("assumptions", {}).items() if premise_applies(k, s["config"])
                and not (k == "samples_delta_a_above_bound" and s.get("apriori_tube", "established") != "established")],
              ["containment while every earlier eta and all noise were in their bounds",
               s["containment"]["steps_with_assumptions_held"], s["containment"]["violations_while_assumptions_held"]],
              ["cost <= bound while the assumptions held", "-", s["cost"]["violations_while_assumptions_held"]]]
    sec = [Section("Checks", table(checks, ["check", "checks", "violations"]) + (
        "<p>Every check here can fail, except the rows marked 'cannot fail here' (the sampler draws the soil, "
        "the arm and the noise inside what the controller assumes unless the configuration widens them on "
        "purpose: sample_range_scale, mass_mismatch, noise_sample_scale; the controller holds delta_a inside "
        "the tube's bound): each compares a simulated quantity "
        "with a bound computed before the sample ran. The last two rows test the set arithmetic itself: a violation "
        "there is a bug. Violations "
        "in the first rows with none in the last two mean a broken premise (eta outside Omega_eta, or noise "
        "beyond its bound), which voids the guarantee. Premises of other Omega_eta methods than this run's are not "
        "listed. "
        f"{s['empty_sets']} empty information sets (data contradicting the bounds).</p>"))]
    bnd = dict(np.load(out_dir / "bounds.npz")) if (out_dir / "bounds.npz").exists() else {}
    if str(s.get("apriori_tube", "")).startswith("did not settle"):
        sec.append(Section("The a-priori guarantee", f'<p class="bad">No a-priori tube: it {s["apriori_tube"]}. '
                                                     "The set-membership checks still ran at every step.</p>"))
    if s.get("tracking_bound_apriori_deg"):
        sec.append(Section("The a-priori guarantee against the worst found", (apriori_section(s, st))))
    if s.get("omega_eta_ingredients") and "part_total" in bnd:
        sec.append(Section("Where Omega_eta's width comes from",
                           (ingredients_section(s, bnd, a, ok, fig_to_img, table))))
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
        sec.append(Section("Objectives at the plant's rate", (objectives_table(s))))
    sec.append(Section("The paper's figures, read each way", paper_metrics_section(s, table)))
    sec.append(Section("Peak torques against the limits", torque_section(s, a, ok, plt, fig_to_img, table)))
    fig, axs = plt.subplots(1, 3, figsize=(11, 3))
    for i, j in enumerate(JOINTS):
        histogram(axs[i], np.rad2deg(a["max_e"][ok, i]), "deg", "set bound", paper=PAPER_DEG[j],
              bound=s["tracking_bound_deg"][j], bound_state=st["set"], failed=n_fail)
        axs[i].set_title(j), axs[i].set_xlabel("per-sample max |e| at the control steps [deg]")
    fig.tight_layout()
    sec.append(Section("Distributions", fig_to_img(fig, "error histograms")))
    fig, axs = plt.subplots(1, 2, figsize=(10, 3))
    if s["cost"]["max_realised_over_bound"] is not None:
        histogram(axs[0], a["max_cost_ratio"][ok], "", "bound (ratio 1)", bound=1.0, bound_state=st["cost"],
              failed=n_fail, log_x=True)
    else:
        axs[0].text(0.5, 0.5, "no cost bound (pd)", ha="center", transform=axs[0].transAxes)
    axs[0].set_xlabel("per-sample max realised cost / guaranteed bound")
    histogram(axs[1], 100 * a["max_tip_err"][ok], "cm", "", paper=1.2, failed=n_fail)
    axs[1].set_xlabel("per-sample max digging (tip-path) error [cm]")
    fig.tight_layout()
    sec.append(Section("Cost and digging error", fig_to_img(fig, "cost and digging histograms")))
    drivers = [("kc_mean", "mean k_c", "along the cut [kN/m^2]", 1e-3),
               ("rho_mean", "mean rho_s", "along the cut [kg/m^3]", 1.0)]
    if "contact_length" in a and np.ptp(a["contact_length"]) > 0:  # sampled (A59); older runs: fixed
        drivers.append(("contact_length", "elastic contact length", "[cm]", 100.0))
    fig, axs = plt.subplots(1, len(drivers), figsize=(5 * len(drivers), 3))
    eb = np.rad2deg(a["max_e"][:, 2])
    top = float(np.nanmax(eb[ok])) if ok.any() else 1.0
    for k, (key, name, unit, sc) in enumerate(drivers):
        xl = f"{name} {unit}"
        axs[k].scatter(a[key][ok] * sc, eb[ok], s=3, label="finite samples")
        if n_fail:
            axs[k].scatter(a[key][~ok] * sc, np.full(n_fail, top), marker="x", color="r", s=12,
                           label=f"failed ({n_fail}), drawn at the top")
        axs[k].set_xlabel(xl), axs[k].set_ylabel("bucket max |e| [deg]")
        if key == "contact_length":
            axs[k].set_xscale("log")  # drawn log-uniform (A59)
        axs[k].legend(fontsize=7)
    corr = [float(np.corrcoef(a[k][ok], a["max_e"][ok, 2])[0, 1]) if ok.sum() > 2 else float("nan")
            for k, *_ in drivers]
    fig.tight_layout()
    sec.append(Section("What drives the worst cases", fig_to_img(fig, "drivers") + (
        "<p>Correlation with the bucket's max error (finite samples): "
        + ", ".join(f"{name} {c:+.2f}" for (_, name, *_), c in zip(drivers, corr)) + ".</p>")))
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
                           (fig7_section(w, bnd, t, fig_to_img))))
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
    if s.get("tail_statistics"):
        sec.append(Section("Statistics that scale with N: violation probabilities and the error tail",
                           tail_section(s, a, ok, fig_to_img, table)))
    if s.get("integration_check", {}).get("figures"):
        sec.append(Section("Integration check: the worst samples at a tenth of the plant's step",
                           integration_section(s["integration_check"], table)))
    tm = s["timing"]
    total = tm.get("analysis_s", tm.get("total_s")) or 0.0
    kept = tm.get("samples_kept", 0)
    note = (f"<p>Resumed: {kept} of the {s['samples']} samples were kept from an interrupted run, so these times "
            f"are of the last segment only, its {tm.get('samples_run', s['samples'] - kept)} samples.</p>"
            if kept else "")
    if tm.get("fine_compile_s"):
        note += (f"<p>The integration check's program compiled during the run, on a second thread "
                 f"({tm['fine_compile_s']:.1f} s): the run shared its cores with it, so its samples/s is a little "
                 "below the loop's own.</p>")
    sec.append(Section("Timing", note + table([[tm["device"], f'{tm["compile_s"]:.1f}', f'{tm["run_s"]:.1f}',
                                                f'{tm.get("samples_run", s["samples"])}', f'{tm["samples_per_s"]:.0f}',
                                                f"{total:.1f}"]],
                                              ["device", "compile [s]", "run [s]", "samples run", "samples/s",
                                               "start to summary [s] (the console's 'analysis')"])))
    prov = dict(s.get("provenance") or {"note": "not recorded: this run predates the provenance block"})
    prov["page_generated"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
    html_text = page("exjax worst-case analysis", sec, verdict=page_verdict(s), provenance=prov, config=s["config"])
    (out_dir / "report.html").write_text(html_text)


def main(argv=None):
    ap = Parser(prog="python -m studies.report", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=pathlib.Path, help="output folder of the run (holds summary.json)")
    args = ap.parse_args(argv)
    for f in ("summary.json", "worst.npz"):
        if not (args.dir / f).exists():
            raise CliError(f"{args.dir / f} is missing: not a worst_case output folder")
    if not _store.has_samples(args.dir):
        raise CliError(f"{args.dir} holds no samples/ (or samples.npz): not a worst_case output folder")
    write_report(args.dir)
    print(f"wrote {args.dir / 'report.html'}")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
