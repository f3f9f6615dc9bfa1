"""One dig with mid-range soil and noise: the pictures of the paper's Figures 3-6 and 8.

    python -m studies.nominal [--out reports/nominal] [--structure single|two_rate]
"""
from __future__ import annotations

import pathlib
import sys

import jax

from studies._cli import Parser, run_cli

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from exjax import simulate as sim  # noqa: E402
from exjax.config import Config, two_rate_config  # noqa: E402
from exjax.report import fig_to_img, page, table  # noqa: E402

JOINTS = ("boom", "stick", "bucket")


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
    ax.set_xlabel("t [s]"), ax.set_ylabel("deg"), ax.legend(), ax.set_title("Fig. 4: desired joint angles")
    figs.append(("Figure 4: desired joint angles", fig_to_img(fig)))
    fig, ax = plt.subplots(figsize=(6, 3))
    for j, n in enumerate(JOINTS):
        ax.plot(t, out["tau_load"][:, j] / 1e3, label=n)
    ax.set_xlabel("t [s]"), ax.set_ylabel("kN m"), ax.legend(), ax.set_title("Fig. 5: true load torques")
    figs.append(("Figure 5: load torques tau_L", fig_to_img(fig)))
    fig, axs = plt.subplots(3, 1, figsize=(6, 5), sharex=True)
    for j, n in enumerate(JOINTS):
        axs[j].plot(t, np.rad2deg(out["e"][:, j]), label="e (true)")
        if np.isfinite(out["track_bound"]).any():
            axs[j].fill_between(t, -np.rad2deg(out["track_bound"][:, j]), np.rad2deg(out["track_bound"][:, j]),
                                alpha=0.2, label="set extent")
        axs[j].set_ylabel(f"{n} [deg]")
    axs[0].legend(fontsize=7), axs[-1].set_xlabel("t [s]"), axs[0].set_title("Fig. 6: joint tracking errors")
    figs.append(("Figure 6: joint tracking errors", fig_to_img(fig)))
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot(t, 100 * out["tip_err"])
    ax.set_xlabel("t [s]"), ax.set_ylabel("cm"), ax.set_title("Fig. 8: digging (tip) error")
    figs.append(("Figure 8: digging error", fig_to_img(fig)))
    return figs


def summary_rows(out):
    rows = []
    for j, n in enumerate(JOINTS):
        rows.append([n, f"{np.rad2deg(np.abs(out['e'][:, j]).max()):.3f}",
                     f"{np.abs(out['tau']).max(0)[j] / 1e3:.1f}", f"{np.abs(out['tau_load'][:, j]).max() / 1e3:.1f}"])
    return rows


def main(argv=None):
    ap = Parser(prog="python -m studies.nominal", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="reports/nominal", help="output directory")
    ap.add_argument("--structure", choices=("single", "two_rate"), default="single",
                    help="single: everything at Ts; two_rate: computed torque at 1 ms")
    ap.add_argument("--controller", choices=("paper", "ctc", "pd"), default="paper", help="controller variant")
    args = ap.parse_args(argv)
    if args.structure == "two_rate":
        cfg = two_rate_config(controller=args.controller)
    else:
        cfg = Config(controller=args.controller)
    model = sim.build_model(cfg)
    out = jax.jit(sim.rollout, static_argnums=2)(model, sim.nominal_sample(model, sim.spec_of(cfg), jax.random.key(0)),
                                                    sim.spec_of(cfg))
    out = {k: np.asarray(v) for k, v in out.items()}
    dest = pathlib.Path(args.out)
    dest.mkdir(parents=True, exist_ok=True)
    np.savez(dest / "rollout.npz", **out)
    figs = figures(model, out, f" ({args.structure})")
    ok = bool(np.all(out["finite"]))
    sections = [("Run", f"<p>Mid-range soil (k_c = {float(model.kc_nom):.0f} N/m^2, rho = {float(model.rho_nom):.0f} "
                        f"kg/m^3), noise U(-0.5, 0.5) deg, controller <b>{args.controller}</b>, structure "
                        f"<b>{args.structure}</b>. Finite throughout: {ok}. Final payload "
                        f"{out['payload'][-1]:.0f} kg; max tip error {100 * out['tip_err'].max():.2f} cm.</p>"),
                ("Per joint", table(summary_rows(out), ["joint", "max |e| [deg]", "peak |tau| [kN m]",
                                                        "peak |tau_L| [kN m]"]))]
    sections += figs
    (dest / "index.html").write_text(page("exjax nominal dig", sections))
    print(f"wrote {dest / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
