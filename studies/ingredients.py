"""Where Omega_eta's width comes from: each ingredient of the bound along the dig against the
realised peak of the same quantity over random and adversarial samples (docs/estimator.md).

    python -m studies.ingredients [--config configs/two_rate.toml] [--samples 256]
        [--adversarial 4] [--budget 1000] [--seed 21] [--out DIR [--force]] [--replot]

Writes DIR/ingredients.json (the table), DIR/ingredients.npz (per-period arrays) and
DIR/ingredients.png (one panel per joint). About 3 minutes on 2 CPU cores at the defaults.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time

import jax

from studies._cli import JOINTS, CliError, Parser, add_out_options, mark_latest, output_dir, run_cli

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exjax import disturbance as dist  # noqa: E402
from exjax import falsify as fz  # noqa: E402
from exjax import search  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402

# bound ingredient -> the realised quantity it bounds (rollout keys with diagnostics)
MATCH = dict(soil="m_soil_peak", friction="m_fric_peak", payload_state="m_rest_peak", mismatch="mismatch_peak",
             observer="observer_peak", total="eta_peak")


def parse(argv):
    from studies._cli import nonneg_int

    p = Parser(prog="python -m studies.ingredients", description=__doc__.split("\n\n")[0],
               epilog="Run time here at the defaults: about 3 minutes.")
    p.add_argument("--config", type=pathlib.Path, default=pathlib.Path("configs/two_rate.toml"),
                   help="TOML config (structured or derived Omega_eta)")
    p.add_argument("--samples", type=nonneg_int, default=256, help="random samples")
    p.add_argument("--adversarial", type=nonneg_int, default=4, help="adversarial starts on the eta objective")
    p.add_argument("--budget", type=nonneg_int, default=1000, help="their budget in simulation-equivalents")
    p.add_argument("--seed", type=int, default=21, help="seed of the random samples")
    add_out_options(p, "ingredients")
    p.add_argument("--replot", action="store_true", help="only redraw DIR/ingredients.png from its saved arrays")
    return p.parse_args(argv)


def per_step_max(model, cfg, spec, samples, chunk=64):
    """Per-period maxima over the given realisations of every MATCH quantity, and their
    per-sample reductions (for seeding the adversarial search)."""
    f = jax.jit(jax.vmap(lambda s: sim.rollout(model, s, spec)))
    n = samples.kc.shape[0]
    best, reds = {}, []
    for s0 in range(0, n, chunk):
        part = jax.tree_util.tree_map(lambda a: a[s0: s0 + chunk], samples)
        out = f(part)
        ok = np.asarray(jnp.all(out.finite, axis=-1))
        for v in (*MATCH.values(), "eps_peak"):
            val = np.asarray(getattr(out, v))
            m = val[ok].max(axis=0) if ok.any() else np.zeros_like(val[0])
            best[v] = m if v not in best else np.maximum(best[v], m)
        reds.append({k: np.asarray(v) for k, v in mc.reduce_rollout(out).items()})
        print(f"[ingredients] {min(s0 + chunk, n)}/{n} realisations", file=sys.stderr, flush=True)
    return best, {k: np.concatenate([r[k] for r in reds]) for k in reds[0]}


def main(argv=None):
    from studies._cli import load_config

    args = parse(argv)
    cfg = load_config(args.config)
    if cfg.eta_method not in ("structured", "derived") or cfg.controller == "pd":
        raise CliError("ingredients are split for the structured and derived Omega_eta (two-rate, paper or ctc)")
    if args.replot:
        args.out = args.out or pathlib.Path("reports/ingredients/latest")
        if not (args.out / "ingredients.npz").exists():
            raise CliError(f"{args.out / 'ingredients.npz'} is missing: nothing to redraw")
        replot(args.out, cfg)
        print(f"[ingredients] redrew {args.out / 'ingredients.png'}")
        return 0
    if args.samples == 0:
        raise CliError("--samples must be at least 1")
    out_dir = output_dir(args, "ingredients", f"{args.config.stem}-n{args.samples}-s{args.seed}")
    t0 = time.perf_counter()
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), diagnostics=True)
    key = jax.random.key(args.seed)
    rand = jax.vmap(lambda i: mc.sample_one(model, cfg, key, i, spec))(jnp.arange(args.samples))
    real_r, red = per_step_max(model, cfg, spec, rand)
    real_a = None
    if args.adversarial:
        print(f"[ingredients] adversarial search on eta: {args.adversarial} starts, {args.budget} sim-eq",
              file=sys.stderr, flush=True)
        _, best, _ = search.adversarial_from(model, cfg, sim.spec_of(cfg), key, red, args.adversarial, "eta",
                                             args.budget)
        real_a, _ = per_step_max(model, cfg, spec, best)
        np.savez(out_dir / "adversarial_realisations.npz", **{f: np.asarray(getattr(best, f)) for f in fz.FIELDS})
    parts = dist.ingredients(model, cfg)
    bound = {k: v for k, v in parts.items() if k not in ("payload", "state", "margin", "corner_envelope_margin")}
    if cfg.eta_method == "structured":
        bound["payload_state"] = parts["payload"] + parts["state"]
        bound["soil"] = parts["soil"]
    else:
        bound["soil"] = parts["corner_envelope_margin"]
        bound["payload_state"] = parts["payload"]
    bound["mismatch"] = np.asarray(model.bounds.mismatch_bound)
    table = {}
    for name, key_r in MATCH.items():
        row = {}
        for i, j in enumerate(JOINTS):
            b = float(bound[name][:, i].max())
            r = float(real_r[key_r][:, i].max())
            a = float(real_a[key_r][:, i].max()) if real_a is not None else None
            worst = max(r, a or 0.0)
            row[j] = dict(bound=b, random=r, adversarial=a, ratio=b / worst if worst > 0 else None)
        table[name] = row
    stated = np.deg2rad(np.stack([cfg.observer_angle_bound_deg, cfg.observer_rate_bound_deg]))
    obs_err = dict(stated_deg=np.rad2deg(stated).tolist(),
                   random_deg=np.rad2deg(real_r["eps_peak"].max(axis=0)).tolist(),
                   adversarial_deg=np.rad2deg(real_a["eps_peak"].max(axis=0)).tolist() if real_a is not None else None,
                   note="rows: |th - q| [deg], |thd - qd| [deg/s]; columns boom, stick, bucket; the structured "
                        "method's premise (A41)")
    summary = dict(config=str(args.config), method=cfg.eta_method, samples=args.samples, seed=args.seed,
                   adversarial=args.adversarial, budget=args.budget, units="rad/s^2", table=table,
                   observer_error=obs_err,
                   parts_max={k: [float(x) for x in v.max(axis=0)] for k, v in parts.items()},
                   wall_s=time.perf_counter() - t0)
    (out_dir / "ingredients.json").write_text(json.dumps(summary, indent=2))
    np.savez(out_dir / "ingredients.npz", **{f"bound_{k}": v for k, v in bound.items()},
             **{f"part_{k}": v for k, v in parts.items()}, **{f"random_{k}": v for k, v in real_r.items()},
             **({f"adversarial_{k}": v for k, v in real_a.items()} if real_a is not None else {}))
    plot(out_dir, bound, real_r, real_a, cfg)
    mark_latest(out_dir, "ingredients")
    print(f"[ingredients] wrote {out_dir / 'ingredients.json'} ({summary['wall_s']:.0f} s)")
    return 0


def replot(out_dir: pathlib.Path, cfg):
    """Redraw DIR/ingredients.png from DIR/ingredients.npz (no simulation)."""
    z = dict(np.load(out_dir / "ingredients.npz"))
    pick = lambda prefix: {k[len(prefix):]: v for k, v in z.items() if k.startswith(prefix)}  # noqa: E731
    adv = pick("adversarial_")
    plot(out_dir, pick("bound_"), pick("random_"), adv or None, cfg)


def plot(out_dir, bound, real_r, real_a, cfg):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(bound["total"].shape[0]) * cfg.ts
    fig, axes = plt.subplots(3, 1, figsize=(10, 10), sharex=True)
    colors = dict(total="k", mismatch="tab:blue", soil="tab:brown", payload_state="tab:purple",
                  observer="tab:green", friction="tab:gray")
    for i, (ax, j) in enumerate(zip(axes, JOINTS)):
        for name, key_r in MATCH.items():
            c = colors[name]
            ax.plot(t, bound[name][:, i], color=c, lw=1.6, label=f"bound: {name}")
            ax.plot(t, real_r[key_r][:, i], color=c, lw=0, marker=".", ms=3)
            if real_a is not None:
                ax.plot(t, real_a[key_r][:, i], color=c, lw=0, marker="x", ms=3)
        ax.set_yscale("log")
        ax.set_ylim(0.1, 3 * float(np.max(bound["total"][:, i])))
        ax.set_ylabel(f"{j} [rad/s$^2$]")
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.suptitle(f"Omega_eta ingredients ({cfg.eta_method}): lines = bound per period; "
                 f"dots = realised peak, random; x = searched", y=0.995)
    fig.legend(handles, labels, ncol=6, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 0.965), frameon=False)
    axes[-1].set_xlabel("time t [s]")
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(out_dir / "ingredients.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
