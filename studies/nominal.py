"""One dig with mid-range soil and noise: the pictures of the paper's Figures 3-6 and 8.

    python -m studies.nominal [--out DIR [--force]] [--structure two_rate|single]

Without --out each run writes a new reports/nominal/<date>-<time>-<tag>/ (latest: the last).
"""
from __future__ import annotations

import jax

from studies._cli import JOINTS, Parser, add_out_options, mark_latest, output_dir, run_cli

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from exjax import simulate as sim  # noqa: E402
from exjax.config import Config, two_rate_config  # noqa: E402
from exjax.report import GUARANTEE_MEANING, Verdict, fig_to_img, page, paper_accuracy, table  # noqa: E402


def figures(model, out, title_suffix=""):
    t = out["t"]
    figs = []
    fig, ax = plt.subplots(figsize=(6, 3.5))
    tip_des = out["tip_des"]
    ax.plot(tip_des[:, 0], tip_des[:, 1], label="desired tip path")
    ax.plot(out["tip"][:, 0], out["tip"][:, 1], "--", label="true tip")
    ax.axhline(float(model.soil.ground_z), color="brown", lw=1, label="ground")
    ax.set_xlabel("x [m]"), ax.set_ylabel("z [m]"), ax.set_aspect("equal"), ax.legend(fontsize=7)
    ax.set_title("Fig. 3: bucket (tip) trajectory" + title_suffix)
    figs.append(("Figure 3: desired tip path", fig_to_img(fig)))
    fig, ax = plt.subplots(figsize=(6, 3))
    for j, n in enumerate(JOINTS):
        ax.plot(t, np.rad2deg(out["q_des"][:, j]), label=n)
    ax.set_xlabel("time t [s]"), ax.set_ylabel("desired angle [deg]"), ax.legend()
    ax.set_title("Fig. 4: desired joint angles")
    figs.append(("Figure 4: desired joint angles", fig_to_img(fig)))
    fig, ax = plt.subplots(figsize=(6, 3))
    for j, n in enumerate(JOINTS):
        ax.plot(t, out["tau_load"][:, j] / 1e3, label=n)
    ax.set_xlabel("time t [s]"), ax.set_ylabel("load torque tau_L [kN m]"), ax.legend()
    ax.set_title("Fig. 5: true load torques")
    figs.append(("Figure 5: load torques tau_L", fig_to_img(fig)))
    fig, axs = plt.subplots(3, 1, figsize=(6, 5), sharex=True)
    for j, n in enumerate(JOINTS):
        axs[j].plot(t, np.rad2deg(out["e"][:, j]), label="e (true)")
        if np.isfinite(out["track_bound"]).any():
            axs[j].fill_between(t, -np.rad2deg(out["track_bound"][:, j]), np.rad2deg(out["track_bound"][:, j]),
                                alpha=0.2, label="set extent")
        axs[j].set_ylabel(f"{n} [deg]")
    axs[0].legend(fontsize=7), axs[-1].set_xlabel("time t [s]"), axs[0].set_title("Fig. 6: joint tracking errors")
    figs.append(("Figure 6: joint tracking errors", fig_to_img(fig)))
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(t, 100 * out["tip_err"])
    ax.axhline(1.2, color="tab:green", ls="--", label="paper: 1.2 cm")
    ax.set_xlabel("time t [s]"), ax.set_ylabel("tip-path error [cm]"), ax.set_title("Fig. 8: digging (tip) error")
    ax.legend(fontsize=7)
    figs.append(("Figure 8: digging error", fig_to_img(fig)))
    return figs


from studies.metrics import CUT_DEPTH_M  # noqa: E402  the planned cut: a tip error beyond it means the dig is lost


def verdict(out, cfg):
    """The nominal page's verdict: finite, within the cut, the paper's accuracy, containment."""
    finite = bool(np.all(out["finite"]))
    tip = float(np.nanmax(out["tip_err"])) if np.isfinite(out["tip_err"]).any() else float("nan")
    worst = {n: float(np.rad2deg(np.nanmax(np.abs(out["e"][:, j])))) for j, n in enumerate(JOINTS)}
    margin = np.asarray(out.get("margin", np.full((1, 3), np.nan)))
    sets_on = cfg.controller != "pd" and np.isfinite(margin).any()
    lost = (~np.isfinite(margin)).any() if sets_on else False
    details = [paper_accuracy(worst, 100 * tip, "this dig, at the control steps")]
    if not finite:
        status, head = "violated", "Failed: the simulation became non-finite (NaN)"
    elif not tip <= CUT_DEPTH_M:
        status, head = "violated", (f"Arm lost: the tip left its planned path by {100 * tip:.0f} cm, more than "
                                    f"the {100 * CUT_DEPTH_M:.0f} cm cut")
    elif "NOT met" in details[0]:
        status, head = "unclaimed", "Dig completed, outside the paper's accuracy"
    else:
        status, head = "held", "Dig completed within the paper's accuracy"
    if sets_on:
        n_out = int(np.sum(margin < 0))
        details.append(f"Information sets: the true state was outside its set at {n_out} of {margin.size} "
                       f"joint-steps" + (" (containment violated)" if n_out else " (contained throughout)")
                       + ("; some margins are not finite" if lost else "") + ".")
    details.append("One sampled dig with mid-range soil: not a guarantee; python -m studies.worst_case checks "
                   "the guarantee over many samples.")
    return Verdict(head, status, details, [], GUARANTEE_MEANING if sets_on else "")


def summary_rows(out):
    from exjax.config import EXCAVATOR_TORQUE_LIMITS as TORQUE_LIMITS

    rows = []
    for j, n in enumerate(JOINTS):
        peak = np.abs(out['tau']).max(0)[j]
        rows.append([n, f"{np.rad2deg(np.abs(out['e'][:, j]).max()):.3f}", f"{peak / 1e3:.1f}",
                     f"{TORQUE_LIMITS[j] / 1e3:.0f}", f"{peak / TORQUE_LIMITS[j]:.2f}",
                     f"{np.abs(out['tau_load'][:, j]).max() / 1e3:.1f}"])
    return rows


def main(argv=None):
    ap = Parser(prog="python -m studies.nominal", description=__doc__.splitlines()[0])
    add_out_options(ap, "nominal")
    ap.add_argument("--structure", choices=("single", "two_rate"), default="two_rate",
                    help="single: everything at Ts; two_rate: computed torque at 1 ms")
    ap.add_argument("--controller", choices=("paper", "ctc", "pd"), default="paper", help="controller variant")
    args = ap.parse_args(argv)
    dest = output_dir(args, "nominal", f"{args.structure}-{args.controller}")
    if args.structure == "two_rate":
        cfg = two_rate_config(controller=args.controller)
    else:
        cfg = Config(controller=args.controller)
    model = sim.build_model(cfg)
    out = jax.jit(sim.rollout, static_argnums=2)(model, sim.nominal_sample(model, sim.spec_of(cfg), jax.random.key(0)),
                                                    sim.spec_of(cfg))
    out = sim.as_arrays(out)
    np.savez(dest / "rollout.npz", **out)
    figs = figures(model, out, f" ({args.structure})")
    ok = bool(np.all(out["finite"]))
    sections = [("Run", f"<p>Mid-range soil (k_c = {float(model.ctrl.kc_nom):.0f} N/m^2, "
                        f"rho = {float(model.ctrl.rho_nom):.0f} "
                        f"kg/m^3), noise U(-0.5, 0.5) deg, controller <b>{args.controller}</b>, structure "
                        f"<b>{args.structure}</b>. Finite throughout: {ok} (see the verdict for whether the dig "
                        f"worked). Final payload "
                        f"{out['payload'][-1]:.0f} kg; max tip error {100 * out['tip_err'].max():.2f} cm.</p>"),
                ("Per joint", table(summary_rows(out), ["joint", "max |e| [deg]", "peak |tau| [kN m]",
                                                        "reference limit, A49 [kN m]", "peak / limit",
                                                        "peak |tau_L| [kN m]"]))]
    sections += figs
    import dataclasses

    from exjax import provenance

    prov = provenance.collect("studies.nominal", argv)
    (dest / "index.html").write_text(page("exjax nominal dig", sections, verdict=verdict(out, cfg), provenance=prov,
                                          config=dataclasses.asdict(cfg)))
    mark_latest(dest, "nominal")
    print(f"wrote {dest / 'index.html'}")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
