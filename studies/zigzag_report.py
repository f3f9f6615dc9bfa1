"""The zigzag study's page (``studies.zigzag``): the verdict, the table of variants and
the 1 ms traces of the worst sample. ``python -m studies.zigzag_report DIR`` remakes it."""
from __future__ import annotations

import json
import pathlib

import numpy as np

from studies._cli import CliError, Parser, run_cli


def verdict(s):
    from exjax.report import Verdict

    removed = s["removed_by"]
    base = s["variants"].get("baseline")
    details = []
    if base:
        b = base["samples"]
        details.append("Baseline: " + "; ".join(
            f"sample {i}: {v['error_sign_changes_cut']} sign changes of the bucket error in {v['control_steps_cut']} "
            f"control steps in the soil, {v['dominant_hz']:.2f} Hz, peak {v['bucket_peak_deg']:.2f} deg"
            for i, v in b.items()) + ".")
    def peaks(r):
        v = [x["bucket_peak_deg"] for x in r["samples"].values()]
        return f"{min(v):.1f}-{max(v):.1f} deg"

    if removed:
        details.append("Bucket peak at 1 ms where it is removed: " + ", ".join(
            f"{n} {peaks(s['variants'][n])}" for n in removed) + (f", against {peaks(base)} in the baseline"
                                                                 if base else "") + ".")
    kept = [n for n, r in s["variants"].items() if n != "baseline" and not r["zigzag_removed"]]
    if kept:
        details.append(f"Still there with: {', '.join(kept)}.")
    details.append(f"A variant removes the zigzag where the bucket error changes sign at most {s['max_flips']} "
                   "times in the cut, in every sample. One mechanism is changed at a time; the samples are "
                   f"{s['source']} (seed {s['seed']}).")
    if base and base["zigzag_removed"]:
        return Verdict("No zigzag in the baseline: nothing to diagnose on these samples", "info", details)
    head = (f"The zigzag is removed by: {', '.join(removed)}" if removed else
            "No variant removes the zigzag")
    return Verdict(head, "info", details, meaning="A diagnosis on a few samples, not a guarantee.")


def trace_figure(tz, names, idx):
    from exjax.report import fig_to_img, plt

    fig, axs = plt.subplots(5, 1, figsize=(11, 12), sharex=True)
    styles = {names[0]: dict(color="tab:red", lw=0.8), **{n: dict(color=c, lw=0.8) for n, c in
                                                           zip(names[1:], ("tab:blue", "tab:green", "tab:purple"))}}
    for n in names:
        k = f"{n}__{idx}__"
        t = tz[k + "t"]
        st = styles[n]
        axs[0].plot(t, np.rad2deg(tz[k + "e_bucket"]), label=n, **st)
        axs[1].plot(t, tz[k + "tau_load_bucket"] / 1e3, label=n, **st)
        axs[2].plot(t, tz[k + "tip_along_true"], label=f"{n}: true", **st)
        axs[2].plot(t, tz[k + "tip_along_est"], ls=":", label=f"{n}: inner observer's", **st)
        axs[3].plot(t, tz[k + "tau_bucket"] / 1e3, label=n, **st)
        axs[4].plot(t, tz[k + "delta_a_bucket"], label=n, **st)
    k0 = f"{names[0]}__{idx}__"
    axs[2].plot(tz[k0 + "t"], tz[k0 + "tip_along_plan"], "k--", lw=0.8, label="plan")
    axs[2].axhline(0, color="k", lw=0.5)
    labels = ["bucket error e [deg]", "bucket soil torque tau_L [kN m]", "tip velocity along the plan's [m/s]",
              "bucket torque [kN m]", "bucket delta_a [rad/s^2]"]
    for ax, lab in zip(axs, labels):
        ax.set_ylabel(lab, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axs[-1].set_xlabel("time [s] (1 ms samples)")
    axs[0].set_title(f"sample {idx}: {' against '.join(names)}")
    fig.tight_layout()
    return fig_to_img(fig, f"1 ms traces of sample {idx}")


def zoom_figure(tz, names, idx, t0, t1):
    from exjax.report import fig_to_img, plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 3.4))
    for n, c in zip(names, ("tab:red", "tab:blue", "tab:green")):
        k = f"{n}__{idx}__"
        t = tz[k + "t"]
        w = (t >= t0) & (t <= t1)
        axs[0].plot(t[w], np.rad2deg(tz[k + "e_bucket"][w]), color=c, lw=0.9, label=n)
        axs[1].plot(t[w], tz[k + "tip_along_true"][w], color=c, lw=0.9, label=f"{n}: true")
        axs[1].plot(t[w], tz[k + "tip_along_est"][w], color=c, lw=0.9, ls=":", label=f"{n}: estimated")
    for x in np.arange(np.ceil(t0 * 10) / 10, t1, 0.1):
        axs[0].axvline(x, color="0.7", lw=0.5)
    axs[1].axhline(0, color="k", lw=0.5)
    axs[0].set_ylabel("bucket error e [deg]"), axs[1].set_ylabel("tip velocity along the plan's [m/s]")
    for ax in axs:
        ax.set_xlabel("time [s]"), ax.legend(fontsize=7), ax.grid(alpha=0.3)
    axs[0].set_title("grey lines: the 0.1 s control steps", fontsize=8)
    fig.tight_layout()
    return fig_to_img(fig, f"zoom of sample {idx}")


def write_report(out_dir: pathlib.Path):
    from exjax.report import page, table

    s = json.loads((out_dir / "summary.json").read_text())
    tz = np.load(out_dir / "traces.npz")
    rows = []
    for n, r in s["variants"].items():
        for i, v in r["samples"].items():
            rows.append([n, i, f"{v['error_sign_changes_cut']} / {v['control_steps_cut']}", f"{v['dominant_hz']:.2f}",
                         f"{v['bucket_peak_deg']:.2f}", f"{v['bucket_rms_cut_deg']:.2f}",
                         v["soil_torque_sign_changes_cut"], v["tip_reversals_cut"], v["estimated_tip_reversals_cut"],
                         f"{v['peak_bucket_torque_kNm']:.0f}", "removed" if r["zigzag_removed"] else "there"])
    header = ["variant", "sample", "sign changes of e (control steps in the soil)", "dominant frequency [Hz]",
              "bucket peak |e| at 1 ms [deg]", "RMS in the cut [deg]", "soil torque sign changes (1 ms)",
              "true tip reversals", "estimated tip reversals", "peak bucket torque [kN m]", "zigzag"]
    desc = "".join(f"<li><b>{n}</b>: {r['description']}</li>" for n, r in s["variants"].items())
    sections = [("Variants", f"<ul>{desc}</ul>" + table(rows, header))]
    names = [n for n in ("baseline", "soil_ff_plan", "noise_free") if n in s["variants"]]
    if names:
        idx = s["indices"][0]
        sections.append(("Traces at 1 ms, the worst sample", trace_figure(tz, names[:2], idx)
                         + "<p>The tip velocity is projected on the plan's direction of travel: below zero the "
                           "teeth move backwards and the soil force turns round.</p>"))
        t = tz[f"{names[0]}__{idx}__t"]
        sections.append(("Zoom: 0.6 s in the cut", zoom_figure(tz, names[:2], idx, 2.0, 2.6) if t[-1] > 2.6 else ""))
    (out_dir / "report.html").write_text(page("exjax: the bucket's zigzag", sections, verdict=verdict(s),
                                              provenance=s.get("provenance"), config=s.get("config")))


def main(argv=None):
    ap = Parser(prog="python -m studies.zigzag_report", description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=pathlib.Path, help="output folder of studies.zigzag")
    args = ap.parse_args(argv)
    for f in ("summary.json", "traces.npz"):
        if not (args.dir / f).exists():
            raise CliError(f"{args.dir / f} is missing: not a studies.zigzag output folder")
    write_report(args.dir)
    print(f"wrote {args.dir / 'report.html'}")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
