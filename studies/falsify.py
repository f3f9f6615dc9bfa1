"""Adversarial worst-case search: the soil, noise and initial state that hurt most.

    python -m studies.falsify [--config FILE.toml] [--gains gains.json]
        [--objective bucket ...] [--method gradient cmaes random] [--budget 2000]
        [--runs 10] [--seed 0] [--baseline DIR] [--out DIR [--force]]

Each (objective, method) pair runs ``--runs`` seeded searches of ``--budget``
simulation-equivalents each (exjax.falsify). Writes DIR/summary.json (a list
``results``), DIR/best_<objective>_<method>.npz (the worst realisation found, re-run
in a fresh forward simulation) and DIR/report.html. ``--baseline`` names a
``studies.worst_case`` output of the same configuration, whose random samples give
``random_best_10000``. Run time: about 20 s per run of 2000 on the two-rate loop here, so
the defaults (one objective, three methods, 10 runs) take about 10-15 minutes. Without --out
each run writes a new reports/falsify/<date>-<time>-<tag>/ (latest: the last).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from studies import _dist, _store
from studies._cli import (OBJ_NAMES, CliError, Parser, Progress, add_out_options, checkpoint, enable_compile_cache,
                          interrupt_seen, mark_latest, output_dir, positive_int, run_cli, setup_host_devices)

setup_host_devices()

import jax  # noqa: E402



def positive_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return v


def fraction(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}") from None
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text!r}")
    return v


def parse(argv):
    ap = Parser(prog="python -m studies.falsify", description=__doc__.splitlines()[0],
                epilog="Run time here: about 20-30 s per run of 2000 simulation-equivalents on the two-rate loop; "
                       "the defaults (one objective, three methods, 10 runs each) take about 10-15 minutes.")
    ap.add_argument("--config", type=pathlib.Path, default=None,
                    help="TOML file of exjax.Config keys on top of Config's defaults; default: the two-rate "
                         "configuration (exjax.config.TWO_RATE), as studies.worst_case")
    ap.add_argument("--gains", type=pathlib.Path, default=None, help="gains.json written by studies.tune")
    ap.add_argument("--objective", nargs="+", choices=OBJ_NAMES, default=["bucket"], help="objectives to search")
    ap.add_argument("--method", nargs="+", choices=("gradient", "cmaes", "random"),
                    default=["gradient", "cmaes", "random"], help="search methods")
    ap.add_argument("--budget", type=positive_float, default=2000.0,
                    help="simulation-equivalents per run (a gradient evaluation counts its measured cost)")
    ap.add_argument("--runs", type=positive_int, default=10, help="seeded runs per objective and method")
    ap.add_argument("--seed", type=int, default=0, help="base seed; run r of a method uses 1000 + 100 seed + r")
    ap.add_argument("--baseline", type=pathlib.Path, default=None,
                    help="a studies.worst_case output directory of the same configuration (random baseline)")
    ap.add_argument("--starts", type=positive_int, default=8, help="gradient: starts per batch")
    ap.add_argument("--lr", type=positive_float, default=0.2, help="gradient: Adam step in unit coordinates")
    ap.add_argument("--pool-fraction", type=fraction, default=0.1,
                    help="gradient: share of the budget spent on the random pool its starts are taken from; "
                         "0: start from the nominal realisation, starts differing in step size")
    ap.add_argument("--full-budget", action="store_true",
                    help="keep searching after a run has falsified (default: a falsified run stops there)")
    add_out_options(ap, "falsify")
    _dist.add_options(ap, "search runs (numbered over objectives, methods and runs)")
    args = ap.parse_args(argv)
    _dist.check(args)
    return args


def load_baseline(path: pathlib.Path, cfg):
    """Per-sample reductions of a worst_case run of the same configuration."""
    try:
        summary = json.loads((path / "summary.json").read_text())
        arrays = _store.load_samples(path)
    except FileNotFoundError as e:
        raise CliError(f"--baseline {path}: missing {pathlib.Path(e.filename).name}") from None
    except (json.JSONDecodeError, ValueError, OSError) as e:
        raise CliError(f"--baseline {path}: unreadable ({e})") from None
    from exjax.config import same_as_saved

    if not same_as_saved(summary.get("config"), cfg):
        raise CliError(f"--baseline {path} was run with another configuration")
    if summary.get("dtype", "float64") != "float64":
        raise CliError(f"--baseline {path} ran in {summary['dtype']}; the searches run in float64")
    if "peak_e_sub" not in arrays:
        raise CliError(f"--baseline {path} predates the per-substep objectives; rerun studies.worst_case")
    return arrays, summary


def random_best(obj, arrays):
    import numpy as np

    try:
        v = np.asarray(obj.exact(arrays), float)
    except KeyError:  # a baseline saved before this objective existed
        return None
    ok = arrays["finite"].astype(bool) & np.isfinite(v)
    if not ok.any():
        return None
    return float(np.max(v[ok]) if obj.sense == "max" else np.min(v[ok]))


def job_hash(cfg, args):
    """What every process's list of runs and their budgets depend on."""
    import dataclasses
    import hashlib

    from exjax.config import comparable

    blob = json.dumps([comparable(dataclasses.asdict(cfg)), args.objective, args.method, args.runs, args.seed,
                       args.budget, args.starts, args.lr, args.pool_fraction, args.full_budget], sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def main(argv=None):
    args = parse(argv)
    t_start = time.perf_counter()
    from studies._cli import load_config

    from exjax.config import TWO_RATE

    cfg = load_config(args.config, None, args.gains, base=None if args.config else TWO_RATE)
    baseline = load_baseline(args.baseline, cfg) if args.baseline else None
    output_dir(args, "falsify", f"{args.config.stem if args.config else 'default'}-{'-'.join(args.objective)}")
    jax.config.update("jax_enable_x64", True)
    args.proc, args.n_proc = _dist.start(args)
    # before any process writes there; the name carries what the job list depends on, so
    # processes started with different arguments stop here with a one-line error
    _dist.barrier(f"exjax falsify: --out checked for {job_hash(cfg, args)}", args.n_proc)
    from exjax import provenance

    args.provenance = provenance.collect("studies.falsify", argv, args.config, args.seed)
    enable_compile_cache()
    from exjax import falsify as fz
    from exjax import simulate as sim

    if cfg.controller == "pd" and any(o in ("containment", "cost") for o in args.objective):
        raise CliError("the pd controller has no information sets: containment and cost do not apply")
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    ev = fz.Evaluator(model, cfg, spec, starts=args.starts)
    replay_fn = jax.jit(sim.rollout, static_argnums=2)
    results, traces = [], {}
    try:
        search_all(fz, ev, args, model, spec, replay_fn, baseline, results, traces)
    except KeyboardInterrupt:  # keep what is finished: the entries done so far are written below
        interrupt_seen()
        if args.n_proc > 1:  # the others wait for it in a collective: leave at once, not at shutdown
            print(f"[falsify] process {args.proc}: interrupted; the other processes stop when JAX's "
                  "coordination service misses it (its heartbeat, about 100 s); rerun the search",
                  file=sys.stderr, flush=True)
            import os

            os._exit(130)
        print(f"[falsify] interrupted: writing the {len(results)} finished entries", file=sys.stderr)
        interrupted = True
    else:
        interrupted = False
    if args.proc != 0:
        print(f"[falsify] process {args.proc}/{args.n_proc}: its runs are saved in {args.out / 'runs'}; "
              "process 0 writes the summary", file=sys.stderr)
        return 0
    if not results:
        return 130
    write_outputs(args, cfg, ev, results, traces, t_start, interrupted)
    return 130 if interrupted else 0


def search_all(fz, ev, args, model, spec, replay_fn, baseline, results, traces):
    """Every (objective, method) entry, appended to ``results``: in one process as each
    finishes; with P processes, process I runs the runs j with j % P == I (numbered over
    objectives, methods and runs), saves each in --out/runs/, and process 0 summarises
    them all once every process is done."""
    jobs = [(o, m, r) for o in args.objective for m in args.method for r in range(args.runs)]
    mine = set(jobs[args.proc::args.n_proc])
    progress = Progress(len(mine), "falsify", unit="run", every=0.0)
    (args.out / "runs").mkdir(exist_ok=True)
    try:
        _search_all(fz, ev, args, model, spec, replay_fn, baseline, results, traces, progress, mine)
    finally:
        progress.close()


def run_path(args, oname, method, r):
    return args.out / "runs" / f"{oname}_{method}_{r:03d}.npz"


def _search_all(fz, ev, args, model, spec, replay_fn, baseline, results, traces, progress, mine):
    from exjax import search

    grad_costs = {}
    if "gradient" in args.method:  # all up front: the processes meet once, before any run
        for oname in args.objective:
            t0 = time.perf_counter()
            # process 0 measures it and every process counts its budget in it: the runs of
            # P processes spend their budgets as one process would
            cost = ev.measure_grad_cost(fz.OBJECTIVES[oname]) if args.proc == 0 else 0.0
            grad_costs[oname] = _dist.from_process_0(cost, args.n_proc)
            how = "to compile and measure" if args.proc == 0 else "waiting for process 0's measurement"
            progress.write(f"[falsify] {oname}: gradient costs {grad_costs[oname]:.1f} simulations "
                           f"({time.perf_counter() - t0:.0f} s {how})")
    for oname in args.objective:
        obj = fz.OBJECTIVES[oname]
        grad_cost = grad_costs.get(oname)
        if grad_cost is not None:
            ev.grad_cost = grad_cost
        for method in args.method:
            runs = []
            for r in range(args.runs):
                if (oname, method, r) not in mine:
                    continue
                seed = 1000 + 100 * args.seed + r
                stop = obj.falsified is not None and not args.full_budget
                res = run_one(fz, ev, obj, method, args, seed, stop)
                search.save_run(run_path(args, oname, method, r), res)
                runs.append(res)
                fals = "" if obj.falsified is None else (
                    f", falsified after {res.sims_to_falsify:.0f}" if res.sims_to_falsify is not None else
                    ", not falsified")
                progress.update(1, f"{oname} / {method} run {r + 1}/{args.runs}: {res.best_value:.6g} {obj.unit}"
                                   f"{fals} ({res.sims_used:.0f} sims, {res.wall_s:.1f} s)")
                checkpoint()  # a Ctrl-C whose KeyboardInterrupt was lost (_signals._on_interrupt): the run is saved
            if args.n_proc == 1:
                results.append(summarise_entry(fz, obj, method, runs, args, grad_cost, ev, model, spec, replay_fn,
                                               baseline, traces))
    if args.n_proc == 1:
        return
    _dist.barrier("exjax falsify: runs saved", args.n_proc)
    if args.proc != 0:
        return
    for oname in args.objective:
        for method in args.method:
            runs = [search.load_run(run_path(args, oname, method, r)) for r in range(args.runs)]
            results.append(summarise_entry(fz, fz.OBJECTIVES[oname], method, runs, args, grad_costs[oname], ev,
                                           model, spec, replay_fn, baseline, traces))


def write_outputs(args, cfg, ev, results, traces, t_start, interrupted):
    import dataclasses

    import numpy as np

    summary = dict(provenance=getattr(args, "provenance", None), interrupted=interrupted,
                   config=json.loads(json.dumps(dataclasses.asdict(cfg))),
                   config_file=str(args.config) if args.config else None, seed=args.seed,
                   budget=args.budget, runs=args.runs, results=results,
                   device=f"{len(jax.devices())} x {jax.devices()[0].device_kind} ({jax.devices()[0].platform})",
                   forward_s_per_sample=getattr(ev, "forward_s_per_sample", None), processes=args.n_proc,
                   total_s=time.perf_counter() - t_start)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    np.savez(args.out / "traces.npz", **{f"{k}__{f}": v for k, tr in traces.items() for f, v in tr.items()})
    from studies.falsify_report import write_report

    write_report(args.out)
    for e in results:
        print(f"[falsify] {e['objective']} / {e['method']}: best {e['best']:.6g} {e['unit']}, "
              f"random_best_10000 {e['random_best_10000']}, falsified in {e['falsified_runs']}/{e['runs']} runs")
    mark_latest(args.out, "falsify")
    print(f"[falsify] report: {args.out / 'report.html'} ({time.perf_counter() - t_start:.0f} s)")


def run_one(fz, ev, obj, method, args, seed, stop):
    from exjax import search

    # a falsified run stops there unless --full-budget
    return search.RUNNERS[method](ev, obj, args.budget, seed, lr=args.lr, pool_fraction=args.pool_fraction,
                                  stop_on_falsify=stop)


def summarise_entry(fz, obj, method, runs, args, grad_cost, ev, model, spec, replay_fn, baseline, traces):
    import numpy as np

    vals = np.array([r.best_value for r in runs])
    scores = np.where(np.isfinite(vals), obj.score(vals), -np.inf)
    ib = int(np.argmax(scores))
    best = runs[ib].best
    entry = dict(objective=obj.name, unit=obj.unit, sense=obj.sense, method=method, runs=len(runs),
                 budget=args.budget, best_per_run=[float(v) for v in vals],
                 sims_used_per_run=[float(r.sims_used) for r in runs],
                 failed_evaluations=int(sum(r.failed_evaluations for r in runs)),
                 falsified_runs=sum(r.sims_to_falsify is not None for r in runs) if obj.falsified else 0,
                 sims_to_falsify_per_run=[r.sims_to_falsify for r in runs],
                 history=[r.history for r in runs],
                 timing=dict(wall_s_per_run=[r.wall_s for r in runs], grad_cost_sims=grad_cost))
    fs = [r.sims_to_falsify for r in runs if r.sims_to_falsify is not None]
    entry["median_sims_to_falsify"] = float(np.median(fs)) if fs and obj.falsified else None
    entry["random_best_10000"] = random_best(obj, baseline[0]) if baseline else None
    entry["random_baseline_samples"] = int(baseline[0]["index"].shape[0]) if baseline else None
    if best is None:
        entry.update(best=float("nan"), reproduced=None)
        return entry
    s = jax.tree_util.tree_map(jax.numpy.asarray, best)
    out, red = fz.replay(model, spec, s, replay_fn)
    value = float(np.asarray(obj.exact(red)))
    search_value = float(vals[ib])
    entry.update(best=value, search_value=search_value,
                 search_rel_diff=abs(value - search_value) / max(abs(value), 1e-300),
                 reproduced=bool(abs(value - search_value) <= 1e-9 * max(1.0, abs(value))),
                 inside_ranges=fz.inside(ev.mid, ev.half, s),
                 best_falsified=bool(np.asarray(obj.falsified(red))) if obj.falsified else False,
                 best_all_objectives={k: float(np.asarray(o.exact(red))) for k, o in fz.OBJECTIVES.items()
                                      if not (k in ("containment", "cost") and ev.cfg.controller == "pd")})
    if entry["random_best_10000"] and obj.sense == "max":
        entry["found_over_random"] = value / entry["random_best_10000"]
    name = f"best_{obj.name}_{method}.npz"
    fz.save_realisation(args.out / name, s, objective=obj.name, method=method, value=value)
    again, _ = fz.load_realisation(args.out / name)
    _, red2 = fz.replay(model, spec, again, replay_fn)
    entry["npz"] = name
    entry["npz_rerun_bitwise"] = bool(float(np.asarray(obj.exact(red2))) == value)
    traces[f"{obj.name}_{method}"] = dict(
        e_sub=out["e_sub"].reshape(-1, 3), tip_err_sub=out["tip_err_sub"].reshape(-1), e=out["e"],
        set_support=out["set_support"], margin=out["margin"], eta_ratio=out["eta_ratio"], kc=np.asarray(s.kc),
        rho=np.asarray(s.rho), noise=np.asarray(s.noise).reshape(-1, 3), x0=np.asarray(s.x0),
        tau_peak=out["tau_peak"].max(axis=0), tau_cmd_peak=out["tau_cmd_peak"].max(axis=0))
    return entry


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
