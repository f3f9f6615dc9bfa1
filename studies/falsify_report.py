"""The falsification study's self-contained HTML page, from its saved results.

    python -m studies.falsify_report DIR
"""
from __future__ import annotations

import html
import json
import pathlib

import numpy as np

from studies._cli import JOINTS, CliError, Parser, run_cli


def _falsifiable():
    """The objectives that can falsify the guarantee (the library's, not a copy of the list)."""
    from exjax import falsify as fz

    return {k for k, o in fz.OBJECTIVES.items() if o.falsified is not None}


def bound_objectives():
    """The falsifiable objectives that attack a bound itself (containment, eta, cost, tube), not a
    premise: "premise" (the max of every premise's ratio) and the single-premise ones (a column)."""
    from exjax import falsify as fz

    return {k for k in _falsifiable() if k != "premise" and fz.OBJECTIVES[k].column is None}


COLORS = dict(gradient="tab:red", cmaes="tab:blue", random="tab:gray")


def _fmt(value, unit):
    """A found value as the page shows it: a ratio to a bound with 6 digits, so that one just past
    1 (a break: 1.00028) cannot read as 1 or as one just below it; other units with 4."""
    return f"{value:.6g}" if unit == "ratio" else f"{value:.4g}"


def _convergence(plt, entries, unit):
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for e in entries:
        c = COLORS.get(e["method"], "k")
        for i, h in enumerate(e["history"]):
            if not h:
                continue
            h = np.asarray(h, float)
            ax.step(h[:, 0], h[:, 1], where="post", color=c, alpha=0.35, lw=1,
                    label=f"{e['method']} ({e['runs']} runs)" if i == 0 else None)
    rb = entries[0].get("random_best_10000")
    if rb is not None:
        ax.axhline(rb, color="k", ls="--", lw=1,
                   label=f"worst of {entries[0]['random_baseline_samples']} random samples")
    o = entries[0]
    if o["objective"] == "containment":
        ax.axhline(0.0, color="tab:red", ls=":", lw=1, label="set lost the true state below")
        ax.set_yscale("symlog", linthresh=1e-9)  # margins run from O(1) down to round-off
    elif o["objective"] in _falsifiable() and o["sense"] == "max":  # ratios to a bound: broken above 1
        ax.axhline(1.0, color="tab:red", ls=":", lw=1, label="bound exceeded above")
    ax.set_xlabel("simulation-equivalents")
    ax.set_ylabel(f"best {o['objective']} found [{unit}]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def _worst(plt, tr, knots_x, noise_bound_deg, dt_sub, ts, name):
    figs = []
    fig, axes = plt.subplots(1, 2, figsize=(9, 2.8))
    axes[0].plot(knots_x, tr["kc"] / 1e3, "o-")
    axes[0].set_xlabel("x along the cut [m]")
    axes[0].set_ylabel("k_c [kN/m^2]")
    axes[1].plot(knots_x, tr["rho"], "o-")
    axes[1].set_xlabel("x along the cut [m]")
    axes[1].set_ylabel("rho_s [kg/m^3]")
    fig.suptitle(f"{name}: soil along the cut")
    fig.tight_layout()
    figs.append(fig)
    noise = np.rad2deg(tr["noise"])
    t_n = np.arange(noise.shape[0]) * (10.0 / noise.shape[0])
    e = np.rad2deg(tr["e_sub"])
    t_e = np.arange(e.shape[0]) * dt_sub
    fig, axes = plt.subplots(3, 2, figsize=(10, 6.5), sharex=True)
    for j, jn in enumerate(JOINTS):
        axes[j, 0].plot(t_n, noise[:, j], lw=0.2, color="tab:blue", alpha=0.35, label="every value")
        w = max(1, int(round(0.1 / (t_n[1] - t_n[0])))) if len(t_n) > 1 else 1
        axes[j, 0].plot(t_n[w - 1:], np.convolve(noise[:, j], np.ones(w) / w, mode="valid"), lw=0.9, color="k",
                        label="0.1 s running mean")
        axes[j, 0].axhline(noise_bound_deg, color="k", lw=0.5, ls="--")
        axes[j, 0].axhline(-noise_bound_deg, color="k", lw=0.5, ls="--")
        axes[j, 0].set_ylabel(f"{jn} noise [deg]")
        axes[j, 1].plot(t_e, e[:, j], lw=0.6)
        axes[j, 1].set_ylabel(f"{jn} e [deg]")
    axes[0, 0].legend(fontsize=6, loc="lower left")
    axes[2, 0].set_xlabel("t [s]")
    axes[2, 1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: angle noise (dashed: its bound) and the tracking error at 1 ms")
    fig.tight_layout()
    figs.append(fig)
    from exjax import sets

    h = tr["set_support"]  # (n, 3, M)
    m = h.shape[-1]
    normals = sets.make_template(m, ts).normals
    ie, ime = 0, m // 2
    e_hi = h[:, :, ie] / float(normals[ie, 0])
    e_lo = h[:, :, ime] / float(normals[ime, 0])
    t_k = np.arange(h.shape[0]) * ts
    fig, axes = plt.subplots(3, 2, figsize=(10, 6.5), sharex=True)
    for j, jn in enumerate(JOINTS):
        axes[j, 0].fill_between(t_k, np.rad2deg(e_lo[:, j]), np.rad2deg(e_hi[:, j]), color="tab:blue", alpha=0.3,
                                step="post", label="Omega_r's e-extent")
        axes[j, 0].plot(t_k, np.rad2deg(tr["e"][:, j]), "k.", ms=2, label="true e")
        axes[j, 0].set_ylabel(f"{jn} e [deg]")
        axes[j, 1].plot(t_k, tr["margin"][:, j], lw=0.8)
        axes[j, 1].axhline(0, color="tab:red", lw=0.6, ls=":")
        axes[j, 1].set_ylabel(f"{jn} margin [-]")
    axes[0, 0].legend(fontsize=7)
    axes[2, 0].set_xlabel("t [s]")
    axes[2, 1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: information set (posterior Omega_r, after the measurement) against the true state; "
                 "containment margin (below 0: lost)", fontsize=9)
    fig.tight_layout()
    figs.append(fig)
    return figs


def _torque_table(traces, cfg, table):
    """Per saved worst realisation: the delivered and the commanded peak torque per joint
    against the limits (A49; the reference ones where the run enforces none)."""
    from exjax.config import EXCAVATOR_TORQUE_LIMITS

    lim = np.asarray(cfg.get("torque_limit", [np.inf] * 3), float)
    enforced = bool(np.any(np.isfinite(lim)))
    lim = lim if enforced else np.asarray(EXCAVATOR_TORQUE_LIMITS)
    rows = [[name.replace("_", " / ", 1), *(f'{tr["tau_peak"][j] / 1e3:.0f} / {tr["tau_cmd_peak"][j] / 1e3:.0f}'
                                           for j in range(3))]
            for name, tr in traces.items() if "tau_cmd_peak" in tr]
    if not rows:
        return "<p>This run was saved before the torques were recorded.</p>"
    head = ["worst realisation (objective / method)",
            *(f"{j} delivered / commanded [kN m] (limit {v / 1e3:.0f})" for j, v in zip(JOINTS, lim))]
    exc = cfg.get("torque_excess_bound", [0.0] * 3)
    return table(rows, head) + ("<p>Limits " + ("enforced as saturation (A49); Omega_eta covers commands up to the "
                                                "limit plus " + " / ".join(f"{v / 1e3:.0f}" for v in exc) + " kN m"
                                                if enforced else "A49, not enforced in this run (reference)") + ".</p>")


def write_report(out_dir: pathlib.Path):
    from exjax.report import fig_to_img, page, plt, table

    s = json.loads((out_dir / "summary.json").read_text())
    tz = np.load(out_dir / "traces.npz")
    traces = {}
    for k in tz.files:
        name, field = k.split("__")
        traces.setdefault(name, {})[field] = tz[k]
    cfg = s["config"]
    knots_x = np.asarray(cfg["knots_x"])
    ts = cfg["ts"]
    dt_sub = ts / cfg["n_sub"]
    rows = []
    for e in s["results"]:
        rb = e.get("random_best_10000")
        ratio = e.get("found_over_random") if e["sense"] == "max" else None  # a ratio of margins means nothing
        rows.append([e["objective"], e["method"], e["runs"], f"{e['budget']:.0f}",
                     f"{_fmt(e['best'], e['unit'])} {e['unit']}",
                     _fmt(np.nanmedian(e['best_per_run']), e['unit']),
                     e["falsified_runs"] if e["objective"] in _falsifiable() else "-",
                     "-" if e["median_sims_to_falsify"] is None else f"{e['median_sims_to_falsify']:.0f}",
                     "-" if rb is None else f"{rb:.4g}", "-" if ratio is None else f"{ratio:.2f}",
                     e.get("reproduced"), e.get("npz_rerun_bitwise")])
    intro = (f"<p>Configuration file: {html.escape(str(s.get('config_file') or 'defaults'))}; {s['runs']} seeded runs "
             f"per method, at most {s['budget']:.0f} simulation-equivalents each (a gradient evaluation counts its "
             f"measured time over a forward one). Device: {html.escape(s['device'])}. Every value is exact, from a "
             f"plain forward run; 'best' is re-simulated from the saved realisation. A falsified run stops there "
             f"unless --full-budget was given. Searched realisations are not independent draws: no scenario "
             f"epsilon applies to them.</p>")
    sections = [("Results", intro + table(rows, ["objective", "method", "runs", "budget", "worst found",
                                                 "median over runs", "falsified runs", "median sims to falsify",
                                                 "random baseline", "found / random", "reproduced",
                                                 "npz re-run bitwise"]))]
    by_obj = {}
    for e in s["results"]:
        by_obj.setdefault(e["objective"], []).append(e)
    for oname, entries in by_obj.items():
        body = fig_to_img(_convergence(plt, entries, entries[0]["unit"]))
        best = max(entries, key=lambda e: (e["best"] if e["sense"] == "max" else -e["best"])
                   if np.isfinite(e["best"]) else -np.inf)
        key = f"{oname}_{best['method']}"
        if key in traces:
            body += (f"<p>The worst realisation ({best['method']}, {_fmt(best['best'], best['unit'])} "
                     f"{best['unit']}):</p>")
            for f in _worst(plt, traces[key], knots_x, cfg["noise_deg"] * cfg["noise_sample_scale"], dt_sub, ts,
                            f"{oname} / {best['method']}"):
                body += fig_to_img(f)
        sections.append((f"Objective: {oname}", body))
    sections.append(("Peak torques of the worst realisations against the limits", _torque_table(traces, cfg, table)))
    prov = dict(s.get("provenance") or {"note": "not recorded: this run predates the provenance block"})
    (out_dir / "report.html").write_text(page("exjax: adversarial worst-case search", sections,
                                              verdict=falsify_verdict(s), provenance=prov, config=cfg))


def falsify_verdict(s):
    """Falsified or not: the searches against every bound the guarantee claims."""
    from exjax.report import GUARANTEE_MEANING, Verdict

    fals = [e for e in s["results"] if e["objective"] in _falsifiable()]
    hits = [e for e in fals if e["falsified_runs"]]
    n_runs = sum(e["runs"] for e in fals)
    bounds = bound_objectives()
    bound_hits = [e for e in hits if e["objective"] in bounds]
    premise_hits = [e for e in hits if e["objective"] not in bounds]

    def runs(es):
        return "; ".join(f"{e['objective']} by {e['method']} in {e['falsified_runs']} of {e['runs']} runs" for e in es)

    if bound_hits:
        status = "violated"
        head = "Guarantee FALSIFIED: " + runs(bound_hits) + (f"; a premise broke too: {runs(premise_hits)}"
                                                               if premise_hits else "")
    elif premise_hits:  # no bound exceeded, but what the bounds rest on failed for admissible inputs
        status = "unclaimed"  # as the worst-case page says it (studies.report)
        head = "Guarantee NOT CLAIMED: a stated premise broke inside every stated range: " + runs(premise_hits)
    elif fals:
        status, head = "held", (f"Not falsified: no bound broken in {n_runs} searched runs on "
                                + ", ".join(sorted({e['objective'] for e in fals})))
    else:
        status, head = "info", "Worst cases searched (no objective of this run can falsify the guarantee)"
    details = ["Searched realisations stay inside the assumed soil, noise and initial-state ranges; a search "
               "that finds none is evidence, not proof: no scenario epsilon applies to them."]
    for e in premise_hits:  # the bounds themselves in the realisation that broke the premise
        b = e.get("best_all_objectives") or {}
        if all(k in b for k in ("containment", "eta", "cost", "tube")):
            details.append(f"{e['objective']} / {e['method']}: its worst realisation "
                           f"({_fmt(e['best'], e['unit'])}) has "
                           f"containment margin {b['containment']:.3g} (below 0: lost), eta ratio {b['eta']:.3g}, "
                           f"cost ratio {b['cost']:.3g} and tube ratio after the first period {b['tube']:.3g} "
                           "(above 1: exceeded); a broken premise voids the claim even where these hold.")
    for e in s["results"]:
        if e["objective"] not in _falsifiable():
            details.append(f"{e['objective']} / {e['method']}: worst {_fmt(e['best'], e['unit'])} {e['unit']}"
                           + (f" (random baseline {e['random_best_10000']:.4g})" if e.get("random_best_10000")
                              is not None else ""))
    return Verdict(head, status, details, [], GUARANTEE_MEANING)


def main(argv=None):
    ap = Parser(prog="python -m studies.falsify_report", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=pathlib.Path, help="output folder of the run (holds summary.json)")
    args = ap.parse_args(argv)
    if not (args.dir / "summary.json").exists():
        raise CliError(f"no summary.json in {args.dir}")
    write_report(args.dir)
    print(args.dir / "report.html")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
