"""Batch Monte-Carlo robustness analysis: does the controller keep its guarantees?

Without --config it analyses the two-rate configuration (exjax.config.TWO_RATE:
computed torque at 1 ms, estimator and delta_a at 0.1 s, the structured Omega_eta), the
one whose guarantee the project claims; ``--config configs/literal.toml`` is the paper
read literally, which loses the arm.

    python -m studies.worst_case [--samples 10000] [--seed 0] [--controller paper|ctc|pd]
        [--config FILE.toml] [--out DIR [--force]] [--chunk 250]
        [--dtype float64|float32] [--resume] [--adversarial K]

Without --out each run writes a new reports/worst_case/<date>-<time>-<tag>/ and
reports/worst_case/latest points to the last finished one; an existing non-empty --out
needs --force (or --resume).

Writes DIR/summary.json, DIR/samples/*.npy (per-sample worst figures and the uncertainty behind
them, memory-mapped), DIR/worst.npz (the worst sample's traces) and DIR/report.html (``python -m
studies.report DIR`` remakes it). Every falsification objective (exjax.falsify) is recorded per
sample at the plant's rate: the run can be the random baseline of ``studies.falsify``. With
``--adversarial K``, K realisations searched by gradient ascent from the K worst random samples
go to DIR/adversarial.npz (reductions) and DIR/adversarial_realisations.npz, reported apart (the
scenario epsilon covers the random samples only); ``--adversarial-objective ... worst_noise`` adds
exjax.worst_noise's constructed noise (about 600 realisations driving each step's eta, e_dot and
the worst e as hard as the noise bound allows); ``--adversarial-rounds 2`` searches again from all."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import sys
import time

from studies import _dist, _store
from studies._cli import (OBJ_NAMES, CliError, Parser, Progress, RunSignals, add_out_options,  # noqa: F401
                          checkpoint, enable_compile_cache, interrupt_seen, load_config, mark_latest, nonneg_int,
                          on_interrupt_say, output_dir, positive_int, run_cli, setup_host_devices)
from studies.integration import integration_check  # noqa: F401  (the run's integration check)

setup_host_devices()

import jax  # noqa: E402


def parse(argv):
    ap = Parser(prog="python -m studies.worst_case", description=__doc__.splitlines()[0],
                epilog="Run time here at the defaults (two-rate, N = 10000): about 2 minutes; with "
                       "--config configs/literal.toml about 30 s (docs/findings.md, Timings).")
    ap.add_argument("--samples", type=positive_int, default=10000, help="number of Monte-Carlo samples N")
    ap.add_argument("--seed", type=int, default=0, help="sample i is a function of (seed, i) alone")
    ap.add_argument("--controller", choices=("paper", "ctc", "pd"), default=None,
                    help="controller variant; %(default)s: the config's own ('paper' unless it says otherwise)")
    ap.add_argument("--config", type=pathlib.Path, default=None,
                    help="TOML file of exjax.Config keys on top of Config's defaults (the paper read literally: "
                         "configs/literal.toml); default: the two-rate configuration, exjax.config.TWO_RATE "
                         "(= configs/two_rate.toml)")
    add_out_options(ap, "worst_case")
    ap.add_argument("--chunk", type=positive_int, default=250,
                    help="samples per compiled batch (250: fastest here of 100-4000, measured; docs/findings.md)")
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                    help="floating-point type of the whole loop (float32: no guarantee; the sets' 1e-12 outward "
                         "rounding is below its round-off, and a saved realisation that float64 contains loses "
                         "containment)")
    ap.add_argument("--gains", type=pathlib.Path, default=None,
                    help="gains.json written by studies.tune (replaces kp, kv, p11, p12, p22, r)")
    ap.add_argument("--resume", action="store_true",
                    help="keep finished chunks of an interrupted run in --out (default: reports/worst_case/latest)")
    ap.add_argument("--adversarial", type=nonneg_int, default=0, metavar="K",
                    help="append K realisations searched by gradient ascent from the K worst random samples "
                         "(exjax.falsify), reported apart from the random ones")
    ap.add_argument("--adversarial-objective", nargs="+", default=["bucket"], choices=OBJ_NAMES + ("worst_noise",),
                    metavar="OBJ",
                    help="what the adversarial search maximises (containment: minimises the margin); several: K "
                         "searched realisations for each, pooled (eta_profile and edot_profile push every control "
                         "step at once, for the tightness ratios; worst_noise: no search, the two-rate noise "
                         "pattern that drives eta, e_dot and e hardest at each step, exjax.worst_noise); one of "
                         f"{', '.join(OBJ_NAMES + ('worst_noise',))}")
    ap.add_argument("--adversarial-budget", type=positive_int, default=2000,
                    help="simulation-equivalents for the search of each objective")
    ap.add_argument("--adversarial-rounds", type=positive_int, default=1, metavar="R",
                    help="R > 1: R - 1 more rounds of each search, from the K worst of the random samples and all "
                         "found so far, worst_noise's too (a chain broke premises neither part broke, session 29)")
    ap.add_argument("--shard", type=shard_spec, default=None, metavar="I/P",
                    help="run only shard I of P (the chunks ci with ci %% P == I) and stop; "
                         "python -m studies.merge makes the summary and report of all P")
    ap.add_argument("--integration-check", type=nonneg_int, default=4, metavar="K",
                    help="re-integrate the K worst samples of each joint and of the digging error with the plant "
                         "at a tenth of its step (RK4) and report both (A47); 0: skip")
    _dist.add_options(ap, "chunks of samples")
    args = ap.parse_args(argv)
    if args.shard and (args.resume or args.adversarial):
        raise CliError("--shard runs chunks only: --resume and --adversarial belong to the merge")
    if args.adversarial_rounds > 1 and not args.adversarial:
        raise CliError("--adversarial-rounds needs --adversarial K > 0")
    _dist.check(args)
    if args.distributed and (args.shard or args.resume):
        raise CliError("--distributed shards the run itself: no --shard or --resume with it")
    return args


def shard_spec(text):
    """I/P with 0 <= I < P."""
    import argparse

    try:
        i, p = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/P (shard I of P), got {text!r}") from None
    if not 0 <= i < p:
        raise argparse.ArgumentTypeError(f"expected 0 <= I < P, got {text!r}")
    return i, p


def fmt(v):
    return "none (no finite sample)" if v is None else f"{v:.4g}"


def resolve_config(args):
    """The run's Config: --config on top of Config's defaults, or the two-rate default."""
    from exjax.config import TWO_RATE

    return load_config(args.config, args.controller, args.gains, base=None if args.config else TWO_RATE)


def config_hash(cfg, args):
    from exjax.config import comparable

    blob = json.dumps([comparable(dataclasses.asdict(cfg)), args.seed, args.dtype, args.chunk], sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def strip_shard_args(argv):
    """The command line without --shard, --out, --force, --resume (what a merge reruns)."""
    out, skip = [], False
    for a in map(str, argv):
        if skip:
            skip = False
            continue
        if a in ("--shard", "--out"):
            skip = True
            continue
        if a.startswith(("--shard=", "--out=")) or a in ("--force", "--resume"):
            continue
        out.append(a)
    return out


def run_tag(args, cfg):
    """The default output folder's tag: config, controller, N, seed."""
    name = args.config.stem if args.config else "default"
    return f"{name}-{cfg.controller}-n{args.samples}-s{args.seed}"


def main(argv=None):
    args = parse(argv)
    t_start = time.perf_counter()
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    enable_compile_cache()
    import numpy as np

    from exjax import montecarlo as mc
    from exjax import simulate as sim

    cfg = resolve_config(args)
    if args.adversarial and cfg.controller == "pd" and (
            {"containment", "cost", "eta_profile"} & set(args.adversarial_objective)):
        raise CliError("the pd controller has no information sets: no containment, cost or eta_profile objective "
                       "to search")
    if args.adversarial and "worst_noise" in args.adversarial_objective and (
            cfg.structure != "two_rate" or cfg.controller == "pd"):
        raise CliError("worst_noise aims the noise at the two-rate inner observer: it needs structure = two_rate "
                       "and the paper or ctc controller")
    out_dir = output_dir(args, "worst_case", run_tag(args, cfg))
    proc, n_proc = _dist.start(args)
    # every process has checked --out above; only then does process 0 clear it
    _dist.barrier("exjax: --out checked", n_proc)
    shard = args.shard if n_proc == 1 else (proc, n_proc)
    from exjax import provenance

    prov = provenance.collect("studies.worst_case", argv, args.config, args.seed)
    chunk_dir = out_dir / "chunks"
    h = config_hash(cfg, args)
    meta_path = chunk_dir / "meta.json"
    if args.resume:
        if not meta_path.exists():
            raise CliError(f"--resume: no interrupted run in {out_dir}")
        meta = json.loads(meta_path.read_text())
        if meta.get("hash") != h:
            raise CliError("--resume: the finished chunks belong to another configuration, seed, dtype or chunk")
    if proc == 0:
        chunk_dir.mkdir(parents=True, exist_ok=True)
        if not args.resume:
            for f in [*chunk_dir.glob("chunk_*.npz"), *chunk_dir.glob("chunk_*.part")]:
                f.unlink()
        meta_path.write_text(json.dumps({"hash": h, "config": dataclasses.asdict(cfg)}, default=str))
    _dist.barrier(f"exjax: --out prepared for run {h}", n_proc)

    t_build = time.perf_counter()
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    build_s = time.perf_counter() - t_build
    print(f"[worst_case] model built in {build_s:.1f} s (IK, Omega_eta)", file=sys.stderr, flush=True)
    checkpoint()  # a Ctrl-C whose KeyboardInterrupt was lost during the build (_signals._on_interrupt)
    devices = jax.devices()
    seed_key = jax.random.key(args.seed)
    n, chunk = args.samples, min(args.chunk, args.samples)
    # The batch program compiles on a second thread while this one compiles the worst trace's; the
    # integration check's then compiles there during the run (an interrupt ends the process at once: exit_process).
    from concurrent.futures import ThreadPoolExecutor

    starts = list(range(0, n, chunk))
    mine = [ci for ci in range(len(starts)) if shard is None or ci % shard[1] == shard[0]]
    paths = {ci: chunk_dir / f"chunk_{starts[ci]:08d}_{min(starts[ci] + chunk, n):08d}.npz" for ci in mine}
    need_batch = any(not p.exists() for p in paths.values())  # a merge (or a finished resume) runs none
    t_programs = time.perf_counter()
    runner = mc.BatchRunner(model, cfg, spec, seed_key, chunk, compile_now=False, reuse=True)
    pool = ThreadPoolExecutor(1)
    batch_future = pool.submit(runner.compile) if need_batch else None
    proto = mc.sample_one(model, cfg, seed_key, 0)
    trace_fn = mc.trace_program(model, spec, proto, reuse=True) if shard is None or (n_proc > 1 and proc == 0) else None
    if batch_future is not None:
        batch_future.result()
    checkpoint()
    k_check = 4 * args.integration_check  # up to K per joint and K for the digging error
    fine_t = {}  # the fine-step program's compile time, filled in by the thread that compiles it
    fine_future = (pool.submit(mc.fine_step_program, model, cfg, spec, seed_key, k_check, timing=fine_t)
                   if trace_fn is not None and k_check else None)
    pool.shutdown(wait=False)
    compile_s = runner.compile_s
    programs_s = time.perf_counter() - t_programs  # the batch and the worst trace's programs
    print(f"[worst_case] batch of {runner.padded} compiled in {compile_s:.1f} s", file=sys.stderr, flush=True)
    done = ran = 0
    progress = Progress(sum(min(starts[ci] + chunk, n) - starts[ci] for ci in mine), "worst_case")
    failed = [0]
    t_run = time.perf_counter()
    pending = None  # the chunk in flight: the next one is dispatched before it is saved

    def finish(job):
        nonlocal done, ran
        ci, s0, s1, path, handle = job
        res = runner.fetch(handle, s0, s1)
        # per-step figures are kept as this chunk's maxima, not per sample (memory flat in N)
        res.update({f"stepmax_{k}": v[None] for k, v in mc.step_maxima(res).items()})
        res.update({f"{_store.STEPARG}{k}": s0 + v[None] for k, v in mc.step_argmax(res).items()})
        for k in mc.STEP_KEYS:
            del res[k]
        tmp = path.with_suffix(".part")  # renamed when complete: an interrupt leaves no torn chunk
        signals.saving = True  # an interrupt now waits for the chunk: raised inside np.savez, it
        try:  # broke the zip's close and ended the run with a traceback instead of exit 130
            with open(tmp, "wb") as f:
                np.savez(f, index=np.arange(s0, s1), **res)
            tmp.replace(path)
        finally:
            signals.saving = False
        done += s1 - s0
        ran += s1 - s0
        failed[0] += int((~res["finite"].astype(bool)).sum())
        progress.update(s1 - s0, f"chunk {ci + 1}/{len(starts)}, {failed[0]} failed so far")
        checkpoint()  # one held while the chunk was saved, or one whose raise was lost

    # SIGTERM (a batch system's time limit, kill) stops the run like Ctrl-C: the saved chunks
    # stay and the message says how to resume. (A job started in the background by a
    # non-interactive shell ignores SIGINT, so this is its way to stop cleanly.)
    signals = RunSignals().install()
    try:
        for ci in mine:
            s0, s1, path = starts[ci], min(starts[ci] + chunk, n), paths[ci]
            if path.exists():
                done += s1 - s0
                progress.update(s1 - s0, "kept from the interrupted run", kept=True)
                continue
            job = (ci, s0, s1, path, runner.dispatch(s0, s1))
            if pending is not None:
                finish(pending)
            pending = job
        if pending is not None:
            finish(pending)
    except KeyboardInterrupt:
        interrupt_seen()
        progress.close()
        how = ("in one process, without --distributed " if n_proc > 1 else "")
        print(f"interrupted: {done}/{n} samples kept in {chunk_dir}; rerun {how}with --resume --out {out_dir}",
              file=sys.stderr)
        return 130
    finally:
        signals.restore()
    progress.close()
    if n_proc > 1:  # process 0 goes on when every process has saved its chunks
        _dist.barrier("exjax: chunks saved", n_proc)
        if proc != 0:
            print(f"[worst_case] process {proc}/{n_proc}: {len(mine)} chunks saved in {chunk_dir}; process 0 "
                  "writes the summary", file=sys.stderr)
            return 0
        ran = n
    run_s = time.perf_counter() - t_run  # the chunk loop's wall time, saving included (all processes')
    on_interrupt_say(f"every sample is saved in {chunk_dir}; rerun with --resume --out {out_dir} for the summary")
    if args.shard is not None:  # a shard stops at its chunks: studies.merge makes the summary
        shard_argv = strip_shard_args(sys.argv[1:] if argv is None else list(argv))
        (out_dir / "shard.json").write_text(json.dumps(dict(
            hash=h, shard=list(args.shard), samples=n, chunk=chunk, chunks=[paths[ci].name for ci in mine],
            argv=shard_argv, run_s=run_s, compile_s=compile_s, provenance=prov), indent=1))
        print(f"[worst_case] shard {args.shard[0]}/{args.shard[1]}: {len(mine)} chunks in {out_dir}; "
              f"python -m studies.merge DIR... --out DIR makes the summary", file=sys.stderr)
        return 0

    t_merge = time.perf_counter()
    try:  # one chunk in memory at a time: the merge's memory does not grow with N
        arrays, stepmax = _store.merge_chunks(sorted(chunk_dir.glob("chunk_*.npz")), out_dir, n,
                                              require=[f"{_store.STEPMAX}{k}" for k in mc.STEP_KEYS])
    except _store.ChunkError as e:
        raise CliError(f"{e}; rerun without --resume" if "older version" in str(e) else str(e)) from None
    merge_s = time.perf_counter() - t_merge

    # worst sample's traces (reproducible from seed and index)
    ok = arrays["finite"]
    score = np.where(ok, arrays["max_e"][:, 2], -np.inf)
    worst = int(np.argmax(score)) if ok.any() else 0
    t_trace = time.perf_counter()
    trace = sim.as_arrays(trace_fn(model, mc.sample_one(model, cfg, seed_key, worst)))
    trace_s = time.perf_counter() - t_trace

    timing = dict(compile_s=compile_s, run_s=run_s, samples_per_s=ran / run_s if ran > 0 else float("nan"),
                  device=f"{len(devices)} x {devices[0].device_kind} ({devices[0].platform})", processes=n_proc,
                  samples_run=int(ran), samples_kept=int(n - ran),  # kept: chunks of an interrupted run (--resume)
                  total_s=None, startup_s=t_build - t_start, build_s=build_s, worst_trace_s=trace_s, merge_s=merge_s,
                  programs_s=programs_s)
    from studies.report import write_report
    from studies.summary import JOINTS, summarise

    t_summary = time.perf_counter()
    summary = summarise(arrays, cfg, args, model, timing, stepmax)
    timing["summary_s"] = time.perf_counter() - t_summary  # the statistics, the tail fits included
    summary["provenance"] = prov
    out_dir.mkdir(parents=True, exist_ok=True)
    from exjax import falsify as fz

    summary["objectives_random"] = fz.objective_worsts(arrays, cfg.controller)
    if fine_future is not None:
        fine_fn = fine_future.result()  # compiled during the run; the check's time starts after it
        t_check = time.perf_counter()
        summary["integration_check"] = integration_check(arrays, fine_fn, args.integration_check, spec)
        timing.update(fine_t, integration_check_s=time.perf_counter() - t_check)
    if args.adversarial:
        from studies.adversarial import add_adversarial

        add_adversarial(summary, args, model, cfg, spec, seed_key, arrays, stepmax, out_dir)
    bounds = dict(tube_e=np.asarray(model.bounds.tube_e), tube_edot=np.asarray(model.bounds.tube_edot),
                  eta_halfwidth=np.maximum(-np.asarray(model.bounds.eta_lo), np.asarray(model.bounds.eta_hi)),
                  mismatch_bound=np.asarray(model.bounds.mismatch_bound))
    if cfg.eta_method in ("structured", "derived") and cfg.controller != "pd":
        from exjax import disturbance as dist

        t_parts = time.perf_counter()
        parts = dist.ingredients(model, cfg)
        timing["ingredients_s"] = time.perf_counter() - t_parts
        bounds.update({f"part_{k}": v for k, v in parts.items()})
        realised = dict(mismatch=arrays["max_mismatch"], observer=arrays["max_observer_part"],
                        total=arrays["max_eta_peak"])
        sel = arrays["finite"].astype(bool)
        summary["omega_eta_ingredients"] = dict(
            units="rad/s^2", bound_max={k: dict(zip(JOINTS, map(float, v.max(axis=0))))
                                        for k, v in parts.items()},
            realised_max_random={k: dict(zip(JOINTS, map(float, v[sel].max(axis=0))))
                                 for k, v in realised.items()},
            note="bound parts add up to the half-width (total); mismatch = every part but the observer's; "
                 "studies.ingredients splits the realised mismatch into its parts")
    bounds.update({f"stepmax_{k}": v for k, v in stepmax.items()})
    np.savez(out_dir / "bounds.npz", **bounds)
    np.savez(out_dir / "worst.npz", worst_index=worst, eta_lo=np.asarray(model.bounds.eta_lo),
             eta_hi=np.asarray(model.bounds.eta_hi), normals=np.asarray(model.est.normals),
             vertex_maps=np.asarray(model.est.vertex_maps), **trace)
    summary["timing"]["analysis_s"] = time.perf_counter() - t_start  # start to summary, what the report shows
    if not summary.get("integration_check", {}).get("converged", True):  # after the adversarial verdict
        summary["verdict"] += "; " + summary["integration_check"]["remark"]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    t_report = time.perf_counter()
    write_report(out_dir)
    summary["timing"]["report_s"] = time.perf_counter() - t_report
    summary["timing"]["total_s"] = time.perf_counter() - t_start
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    mark_latest(out_dir, "worst_case")
    tm = summary["timing"]
    print(f"[worst_case] {summary['verdict']}; report: {out_dir / 'report.html'} (analysis {tm['analysis_s']:.1f} s "
          f"+ report {tm['report_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
