"""Why the paper's 0.1 / 0.2 / 1 deg and 1.2 cm are out of reach: one mechanism changed at a time.

    python -m studies.paper_gap [--samples 500] [--seed 17] [--out DIR [--force]]

Every row is the two-rate paper controller under the A49 torque limits with the
saturation Omega_eta covers (configs/two_rate_limited.toml) and the paper's zero initial
error, with one thing changed: the soil's variation (the plant's k_c, rho_s drawn near
the controller's nominal values while the controller still assumes the paper's ranges),
the angle-noise bound, the gains, the inner rate, the torque limits, the soil estimate.
Each row reports the paper's readings of its figures (A50), how many samples hit a
torque limit, and whether the guarantee held. About 15 s a row here (one compile each).
Without --out each run writes a new reports/paper_gap/<date>-<time>-<tag>/.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time

from studies._cli import (JOINTS, Parser, add_out_options, enable_compile_cache, mark_latest, output_dir, positive_int,
                          run_cli)

LIMITED = pathlib.Path(__file__).resolve().parent.parent / "configs" / "two_rate_limited.toml"


def variants(base):
    """(name, what changed, Config) rows; base: configs/two_rate_limited.toml."""
    r = dataclasses.replace
    x0 = r(base, init_error_sample_scale=0.0)
    known = dict(sample_range_scale=0.01)  # the plant's soil at the controller's nominal, +- 0.5 % of the range
    a49 = base.torque_limit
    return [
        ("ours", "our initial error (uniform in the +-0.5 deg, +-0.5 deg/s initial set)", base),
        ("paper initial", "zero initial error (the paper's Fig. 6); every row below starts so", x0),
        ("no limits", "torque limits off", r(x0, torque_limit=(float("inf"),) * 3, torque_excess_bound=(0.0,) * 3)),
        ("limits x 1.5", "torque limits 1.5 x A49", r(x0, torque_limit=tuple(1.5 * v for v in a49))),
        ("noise 0.1", "angle-noise bound 0.1 deg (assumed and drawn)", r(x0, noise_deg=0.1)),
        ("noise 0.02", "angle-noise bound 0.02 deg", r(x0, noise_deg=0.02)),
        ("soil known", "plant's soil at the nominal k_c, rho_s (the controller assumes the ranges)", r(x0, **known)),
        ("soil known, noise 0.02", "both", r(x0, noise_deg=0.02, **known)),
        ("bucket gains x 4", "bucket Kp 3600, Kv 120 (others 900, 60)", r(x0, kp=(900.0, 900.0, 3600.0),
                                                                          kv=(60.0, 60.0, 120.0))),
        ("gains / 2", "Kp 225, Kv 30 (omega_n halved)", r(x0, kp=(225.0,) * 3, kv=(30.0,) * 3)),
        ("inner 2 ms", "inner loop at 2 ms (n_sub 50; the plant still at 1 ms)", r(x0, n_sub=50, plant_steps=2)),
        ("soil_ff plan", "soil estimate's direction from the plan (A48)", r(x0, soil_ff="plan")),
        ("fade 0.3 m/s", "the controller's soil estimate fades below 0.3 m/s (comp_speed_eps)",
         r(x0, comp_speed_eps=0.3)),
    ]


def readings_configs():
    """The configurations of the readings table: the literal reading, the two-rate default,
    it under the A49 torque limits, and the best found toward the paper (configs/)."""
    from exjax.config import TWO_RATE, Config
    from studies._cli import load_config

    return [("literal (single-rate)", Config()), ("two-rate", Config(**TWO_RATE)),
            ("two-rate, torque-limited", load_config(LIMITED)),
            ("paper target (limited)", load_config(LIMITED.parent / "paper_target.toml"))]


def run_row(cfg, n, seed):
    """Per-sample reductions of n samples of cfg (montecarlo.BatchRunner) and the run time."""
    import jax
    import numpy as np

    from exjax import montecarlo as mc
    from exjax import simulate as sim

    t0 = time.perf_counter()
    model = sim.build_model(cfg)
    runner = mc.BatchRunner(model, cfg, sim.spec_of(cfg), jax.random.key(seed), min(n, 500))
    parts = [runner(s0, min(s0 + runner.padded, n)) for s0 in range(0, n, runner.padded)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, time.perf_counter() - t0


def row_facts(cfg, a):
    """The paper's readings, torque and the guarantee's state of one row."""
    import numpy as np

    from studies.metrics import paper_metrics, torque_facts
    from studies.summary import broken_assumptions, describe_broken

    ok = a["finite"].astype(bool)
    sel = ok if ok.any() else np.ones_like(ok)  # no finite sample: the figures of all (NaN), the row still shown
    viol = int(a["containment_violations"].sum() + a["cost_violations"].sum() + a["eta_violations"].sum())
    broken = broken_assumptions(a, cfg)
    state = ("VIOLATED" if viol or (~ok).any() else "not claimed" if broken["samples_any_broken"] else "held")
    return dict(paper_metrics=paper_metrics(a, sel, cfg), torque=torque_facts(a, sel, cfg), failed=int((~ok).sum()),
                violations=viol, guarantee=state, broken=describe_broken(broken))


def table_rows(rows):
    """HTML table rows: joint errors at 1 ms in the cut, the contour error, torque, guarantee."""
    out = []
    for name, what, f in rows:
        pm = f["paper_metrics"]
        jt = pm["joint_error_deg"]["plant_rate_in_cut"]
        whole = pm["joint_error_deg"]["plant_rate"]
        dig = pm["digging"]["normal_to_path_in_cut"]["cm"]
        same = pm["digging"]["same_time_in_cut"]["cm"]
        sat = f["torque"]["samples_over_limit"] if f["torque"] else {}
        out.append([name, what, *(f'{jt[j]["max"]:.3g}' for j in JOINTS),
                    " / ".join(f'{whole[j]["max"]:.3g}' for j in JOINTS),
                    f'{dig["max"]:.3g}', f'{same["max"]:.3g}',
                    " / ".join(str(sat.get(j, "-")) for j in JOINTS),
                    f["guarantee"] + (f" ({f['broken']})" if f["broken"] else "")])
    return out


READING_PAIRS = (("control_steps", "same_time_control_steps"), ("plant_rate", "same_time_plant_rate"),
                 ("plant_rate_in_cut", "same_time_in_cut"), ("plant_rate_in_cut", "normal_to_path_in_cut"))
"""The joint and the digging reading shown together in one row (studies.metrics)."""


def readings_rows(named):
    """One row per configuration and reading of the paper's figures (A50): (name, facts) pairs
    -> rows of reading, joint errors [deg], digging error [cm and %], samples over a limit."""
    out = []
    for name, f in named:
        pm = f["paper_metrics"]
        sat = f["torque"]["samples_over_limit"] if f["torque"] else {}
        sat_txt = " / ".join(str(sat.get(j, "-")) for j in JOINTS)
        for rd, dd in READING_PAIRS:
            m, d = pm["joint_error_deg"][rd], pm["digging"][dd]
            out.append([name, f"{rd.replace('_', ' ')} / {dd.replace('_', ' ')}",
                        *(f'{m[j]["max"]:.3g}' for j in JOINTS),
                        f'{d["cm"]["max"]:.3g} ({d["percent_of_cut"]["max"]:.3g} %)', sat_txt, f["guarantee"]])
    return out


READINGS_HEADER = ["configuration", "reading (joints / digging)", "boom [deg]", "stick [deg]", "bucket [deg]",
                   "digging [cm] (% of the cut)", "samples over a torque limit", "guarantee"]


HEADER = ["row", "what changed", "boom [deg]", "stick [deg]", "bucket [deg]", "whole run (boom / stick / bucket) [deg]",
          "contour error [cm]",
          "same-time tip error [cm]", "samples over a limit (boom / stick / bucket)", "guarantee"]


def main(argv=None):
    ap = Parser(prog="python -m studies.paper_gap", description=__doc__.splitlines()[0],
                epilog="About 15 s per row here (13 rows).")
    ap.add_argument("--samples", type=positive_int, default=500, help="samples per row")
    ap.add_argument("--seed", type=int, default=17, help="sample i is a function of (seed, i) alone")
    ap.add_argument("--readings", action="store_true",
                    help="instead: every reading of the paper's figures for the literal, two-rate, limited and "
                         "paper-target configurations (the table of studies.reproduce_paper, on more samples)")
    add_out_options(ap, "paper_gap")
    args = ap.parse_args(argv)
    output_dir(args, "paper_gap", f"n{args.samples}-s{args.seed}")
    import jax

    jax.config.update("jax_enable_x64", True)
    enable_compile_cache()
    from exjax import provenance
    from exjax.report import Verdict, table
    from studies._cli import load_config

    prov = provenance.collect("studies.paper_gap", argv, LIMITED, args.seed)
    base = load_config(LIMITED)
    rows, t0 = [], time.perf_counter()
    if args.readings:
        return readings_main(args, prov, base, t0)
    for name, what, cfg in variants(base):
        a, secs = run_row(cfg, args.samples, args.seed)
        f = row_facts(cfg, a)
        rows.append((name, what, f))
        jt = f["paper_metrics"]["joint_error_deg"]["plant_rate_in_cut"]
        errs = " / ".join(f"{jt[j]['max']:.3g}" for j in JOINTS)
        print(f"[paper_gap] {name}: {errs} deg, contour "
              f"{f['paper_metrics']['digging']['normal_to_path_in_cut']['cm']['max']:.3g} cm, {f['guarantee']} "
              f"({secs:.0f} s)", file=sys.stderr, flush=True)
    met = [n for n, _, f in rows if all(f["paper_metrics"]["joint_error_deg"]["plant_rate_in_cut"][j]["max"]
                                        <= f["paper_metrics"]["paper"][j] for j in JOINTS)
           and f["paper_metrics"]["digging"]["normal_to_path_in_cut"]["cm"]["max"] <= 1.2]
    head = ("The paper's figures are reached only where " + ", ".join(met) if met else
            "No row reaches the paper's figures")
    verdict = Verdict(head, "info", [
        f"{args.samples} samples per row (seed {args.seed}); joint errors at every 1 ms state while the plan's teeth "
        "are in the soil, and the contour error (the tip's distance from the planned path, normal to it), the "
        "readings of A50 closest to the paper's figures. Paper: 0.1 / 0.2 / 1 deg and 1.2 cm."], [], "")
    return write_outputs(args, prov, base, t0, [dict(name=n, changed=w, **f) for n, w, f in rows],
                         "exjax: what keeps the paper's figures out of reach",
                         ("One mechanism at a time", table(table_rows(rows), HEADER)), verdict)


def write_outputs(args, prov, base, t0, rows, title, section, verdict):
    """results.json (the rows) and index.html (the section and the run's time) in args.out."""
    import jax

    from exjax.report import page

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(dict(
        samples=args.samples, seed=args.seed, base_config=str(LIMITED.name), provenance=prov, rows=rows), indent=1))
    html = page(title, [section, ("Run", f"<p>{time.perf_counter() - t0:.0f} s on {len(jax.devices())} x "
                                         f"{jax.devices()[0].device_kind}.</p>")],
                verdict=verdict, provenance=prov, config=dataclasses.asdict(base))
    (args.out / "index.html").write_text(html)
    mark_latest(args.out, "paper_gap")
    print(f"wrote {args.out / 'index.html'}")
    return 0


def readings_main(args, prov, base, t0):
    """--readings: the readings table of readings_configs on args.samples samples each."""
    from exjax.report import Verdict, table

    named = []
    for name, cfg in readings_configs():
        a, secs = run_row(cfg, args.samples, args.seed)
        named.append((name, row_facts(cfg, a)))
        print(f"[paper_gap] readings: {name} ({secs:.0f} s)", file=sys.stderr, flush=True)
    verdict = Verdict("Each reading of the paper's figures (A50), per configuration", "info", [
        (f"{args.samples} samples per configuration (seed {args.seed}). "
         "Paper: 0.1 / 0.2 / 1 deg, 1.2 cm = 3.5 %.")], [], "")
    return write_outputs(args, prov, base, t0, [dict(name=n, **f) for n, f in named],
                         "exjax: the paper's figures read each way",
                         ("Readings", table(readings_rows(named), READINGS_HEADER)), verdict)


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
