"""The paper's configuration, side by side with the paper's numbers, and what moves them.

    python -m studies.reproduce_paper [--samples 16] [--out DIR [--force]]

For each controller variant (paper, ctc, pd) in both loop structures (single-rate, the
paper read literally; two-rate, CTC at 1 ms) a batch of sampled digs; then the
two-rate paper controller with one assumption changed at a time (bucket width,
friction, centre of mass, inner-loop rate). Figures 6, 7 (the information sets at
t = 4 s against the true state, drawn from their R-functions) and 8 of the paper. The
defaults take about 3-4 minutes here (16 rollouts of each of 16 configurations, each
compiled). Without --out each run writes a new reports/reproduce_paper/<date>-<time>-<tag>/.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time

from studies._cli import (JOINTS, Parser, add_out_options, enable_compile_cache, mark_latest, output_dir, positive_int,
                          run_cli, setup_host_devices)

setup_host_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from exjax import montecarlo as mc  # noqa: E402
from exjax import sets  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import TWO_RATE, Config  # noqa: E402
from exjax.report import GUARANTEE_MEANING, Verdict, fig_to_img, page, paper_accuracy, table  # noqa: E402
from studies.paper_gap import READINGS_HEADER, readings_configs, readings_rows, row_facts, run_row  # noqa: E402

PAPER = dict(boom=0.1, stick=0.2, bucket=1.0, dig_cm=1.2, dig_pct=3.5)


def variants():
    rows = []
    for structure in ("single", "two_rate"):
        for ctrl in ("paper", "ctc", "pd"):
            kw = TWO_RATE if structure == "two_rate" else {}
            rows.append((f"{ctrl}, {structure}", Config(controller=ctrl, **kw)))
    return rows


def sensitivity():
    base = Config(**TWO_RATE)
    r = dataclasses.replace
    return [
        ("baseline (two-rate, paper)", base),
        ("bucket width 0.6 m", r(base, width=0.6)),
        ("bucket width 1.4 m", r(base, width=1.4)),
        ("no friction", r(base, friction_scale=0.0)),
        ("friction x 3", r(base, friction_scale=3.0)),
        ("COM at 0.4 l", r(base, com_fraction=0.4)),
        ("COM at 0.6 l", r(base, com_fraction=0.6)),
        ("inner loop 2 ms", r(base, n_sub=50, plant_steps=2)),  # the plant still at 1 ms (A58)
        ("inner loop 5 ms", r(base, n_sub=20, plant_steps=5)),
        ("single-rate (literal)", Config()),
    ]


def run_batch(cfg, n, seed):
    """(model, per-step arrays, per-sample reductions as ``paper_gap.run_row`` gives them)
    of the first n samples of (cfg, seed)."""
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    key = jax.random.key(seed)
    batch = jax.vmap(lambda i: mc.sample_one(model, cfg, key, i))(jnp.arange(n))
    out = jax.jit(jax.vmap(sim.rollout, (None, 0, None)), static_argnums=2)(model, batch, spec)
    red = {k: np.asarray(v) for k, v in mc.reduce_rollout(out).items()}
    red.update(kc_min=np.asarray(batch.kc).min(-1), kc_max=np.asarray(batch.kc).max(-1),
               rho_min=np.asarray(batch.rho).min(-1), rho_max=np.asarray(batch.rho).max(-1),
               mass_scale=np.asarray(batch.mass_scale), contact_length=np.asarray(batch.contact_length))
    return model, sim.as_arrays(out), red


def headline(cfg, out):
    ok = out["finite"].all(axis=1)
    sel = ok if ok.any() else np.ones_like(ok)
    e = np.rad2deg(np.abs(out["e"][sel])).max(axis=(0, 1))
    dig = 100 * out["tip_err"][sel].max()
    sets_on = cfg.controller != "pd"
    return dict(e=e, dig_cm=dig, dig_pct=dig / 34.0 * 100, failed=int((~ok).sum()),
                contain_v=int((~out["contained"]).sum()) if sets_on else None,
                cost_v=int((out["cost"] > out["cost_bound"] * (1 + 1e-9)).sum()) if sets_on else None,
                eta_v=int((~out["w_in"]).sum()) if sets_on else None)


def reproduce_verdict(results, n):
    """Whether the paper's numbers are reproduced: its controller, read literally and two-rate."""
    details = []
    met = False
    for name in ("paper, single", "paper, two_rate"):
        h = results[name]
        line = paper_accuracy(dict(zip(JOINTS, map(float, h["e"]))), float(h["dig_cm"]),
                              f"{name.replace('_', '-')}, worst of {n} digs")
        met |= "NOT met" not in line
        viol = sum(h[k] or 0 for k in ("contain_v", "cost_v", "eta_v"))
        details.append(line + f" {h['failed']} failed digs, {viol} violated set checks.")
    head = ("The paper's accuracy is reproduced" if met else
            "The paper's accuracy is NOT reproduced by its controller, read literally or two-rate")
    details.append("The configuration table below is the two-rate one; each row of the tables states its change.")
    return Verdict(head, "held" if met else "violated", details, [], GUARANTEE_MEANING)


def fmt_row(name, h):
    v = lambda x: "-" if x is None else x  # noqa: E731
    return [name, *(f"{x:.3g}" for x in h["e"]), f"{h['dig_cm']:.3g}", f"{h['dig_pct']:.3g}", h["failed"],
            v(h["contain_v"]), v(h["cost_v"]), v(h["eta_v"])]


HEADER = ["configuration", "boom [deg]", "stick [deg]", "bucket [deg]", "digging [cm]", "digging [%]",
          "failed", "containment viol.", "cost viol.", "eta viol."]


def fig6_8(out, title):
    t = out["t"][0]
    ok = out["finite"].all(axis=1)  # a failed sample (NaN or diverged) would squash every axis: named, not drawn
    fig, axs = plt.subplots(4, 1, figsize=(7, 7), sharex=True)
    for j, n in enumerate(JOINTS):
        axs[j].plot(t, np.rad2deg(out["e"][ok, :, j]).T, lw=0.6)
        for sgn in (1, -1):
            axs[j].axhline(sgn * PAPER[n], color="tab:green", ls="--", lw=0.8, label="paper" if sgn > 0 else None)
        axs[j].set_ylabel(f"{n} e [deg]")
    axs[3].plot(t, 100 * out["tip_err"][ok].T, lw=0.6)
    axs[3].axhline(PAPER["dig_cm"], color="tab:green", ls="--", lw=0.8, label="paper: 1.2 cm")
    axs[3].set_ylabel("digging error [cm]"), axs[3].set_xlabel("time t [s]")
    axs[0].legend(fontsize=7, loc="upper left")
    n_fail = int((~ok).sum())
    axs[0].set_title(f"Figs. 6 and 8: {title} (every finite sample"
                     + (f"; {n_fail} failed, not drawn)" if n_fail else ")"),
                     color="r" if n_fail else "k")
    return fig_to_img(fig)


def fig7(model, out, t_s=4.0):
    k = int(round(t_s / float(out["t"][0, 1] - out["t"][0, 0])))
    tmpl = sets.Template(model.est.normals, model.est.vertex_maps)
    fig, axs = plt.subplots(1, 3, figsize=(12, 3.4))
    for j, n in enumerate(JOINTS):
        h = out["set_support"][0, k, j]
        v = np.asarray(sets.vertices(tmpl, jnp.asarray(h)))
        lo, hi = v.min(0), v.max(0)
        pad = 0.6 * (hi - lo) + 1e-9
        ge = np.linspace(lo[0] - pad[0], hi[0] + pad[0], 161)
        gv = np.linspace(lo[1] - pad[1], hi[1] + pad[1], 161)
        pts = np.stack(np.meshgrid(ge, gv), -1)
        phi = np.asarray(sets.rfunction(tmpl, jnp.asarray(h), jnp.asarray(pts)))
        axs[j].contourf(np.rad2deg(ge), np.rad2deg(gv), phi, levels=[0, np.inf], colors=["#9cc3e6"])
        axs[j].contour(np.rad2deg(ge), np.rad2deg(gv), phi, levels=[0], colors="b", linewidths=1)
        axs[j].plot(np.rad2deg(out["e"][0, k, j]), np.rad2deg(out["e_dot"][0, k, j]), "rx", ms=9, label="true state")
        axs[j].set_title(f"{n}, t = {t_s} s")
        axs[j].set_xlabel("e [deg]"), axs[j].set_ylabel("e_dot [deg/s]")
    axs[0].legend(fontsize=7)
    fig.suptitle("Omega_r, the posterior information set (filled: R-function >= 0), and the true state, first sample")
    fig.tight_layout()
    return fig_to_img(fig)


def main(argv=None):
    ap = Parser(prog="python -m studies.reproduce_paper", description=__doc__.splitlines()[0],
                epilog="Run time here at the defaults: about 4 minutes (16 configurations, each compiled).")
    ap.add_argument("--samples", type=positive_int, default=16, help="sampled digs per configuration")
    ap.add_argument("--seed", type=int, default=0, help="sample i is a function of (seed, i) alone")
    add_out_options(ap, "reproduce_paper")
    args = ap.parse_args(argv)
    output_dir(args, "reproduce_paper", f"n{args.samples}-s{args.seed}")
    from exjax import provenance

    prov = provenance.collect("studies.reproduce_paper", argv, None, args.seed)
    enable_compile_cache()
    t0 = time.perf_counter()
    rows, results, figs = [], {}, []
    rows.append(["paper (Gurko et al. 2015)", PAPER["boom"], PAPER["stick"], PAPER["bucket"], PAPER["dig_cm"],
                 PAPER["dig_pct"], "-", "-", "-", "-"])
    done = []  # (cfg, reductions) already run: the readings table reuses them
    for name, cfg in variants():
        model, out, red = run_batch(cfg, args.samples, args.seed)
        done.append((cfg, red))
        h = headline(cfg, out)
        rows.append(fmt_row(name, h))
        results[name] = h
        print(f"[reproduce_paper] {name}: max |e| {np.round(h['e'], 3)} deg, digging {h['dig_cm']:.2f} cm",
              file=sys.stderr, flush=True)
        if cfg.controller == "paper":
            figs.append((f"Figures 6 and 8: paper controller, {cfg.structure}", fig6_8(out, name)))
            if np.isfinite(out["set_support"][0]).all():
                figs.append((f"Figure 7: paper controller, {cfg.structure}", fig7(model, out)))
    srows = []
    for name, cfg in sensitivity():
        model, out, _ = run_batch(cfg, args.samples, args.seed)
        h = headline(cfg, out)
        srows.append(fmt_row(name, h))
        results["sensitivity: " + name] = h
        print(f"[reproduce_paper] {name}: max |e| {np.round(h['e'], 3)} deg, digging {h['dig_cm']:.2f} cm",
              file=sys.stderr, flush=True)
    named = []
    for name, cfg in readings_configs():
        a = next((r for c, r in done if c == cfg), None)
        a = run_row(cfg, args.samples, args.seed)[0] if a is None else a
        named.append((name, row_facts(cfg, a)))
        results["readings: " + name] = named[-1][1]
        print(f"[reproduce_paper] readings: {name}", file=sys.stderr, flush=True)
    (args.out / "results.json").write_text(json.dumps(
        {k: {kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv) for kk, vv in v.items()}
         for k, v in results.items()},
        indent=1))
    sections = [
        ("Side by side", f"<p>Maximum over {args.samples} sampled digs (soil varying along the cut inside the "
                         "paper's ranges, uniform 0.5 deg noise). Violations are counted over all steps and joints. "
                         "The two-rate rows use exjax.config.TWO_RATE: Kp = 900, Kv = 60 at 1 ms "
                         "(docs/assumptions.md A13).</p>"
                         + table(rows, HEADER)),
        ("Which assumption moves the numbers", "<p>Two-rate paper controller, one assumption changed per row.</p>"
         + table(srows, HEADER)),
        ("The paper's figures, read each way", "<p>The same samples through the analyser (montecarlo.BatchRunner), "
         "each reading of docs/assumptions.md A50: joint errors at the control steps, at 1 ms, at 1 ms while the "
         "plan's teeth are in the soil; the digging error as the same-time tip error and as the contour error (normal "
         "to the planned path), in % of the 34 cm cut. Paper: 0.1 / 0.2 / 1 deg, 1.2 cm = 3.5 %. The limited rows "
         "enforce the A49 torque limits; 'samples over a torque limit' counts commands past them (boom / stick / "
         "bucket); paper target starts at zero error (the paper's Fig. 6), the others in the initial set; "
         "python -m studies.paper_gap changes one mechanism at a time.</p>"
         + table(readings_rows(named), READINGS_HEADER)),
    ] + figs
    sections.append(("Run", f"<p>{time.perf_counter() - t0:.0f} s on {len(jax.devices())} x "
                            f"{jax.devices()[0].device_kind}.</p>"))
    (args.out / "index.html").write_text(page("exjax: reproducing Gurko et al. (2015)", sections,
                                              verdict=reproduce_verdict(results, args.samples), provenance=prov,
                                              config=dataclasses.asdict(Config(**TWO_RATE))))
    mark_latest(args.out, "reproduce_paper")
    print(f"wrote {args.out / 'index.html'}")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
