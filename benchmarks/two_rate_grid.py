"""The two-rate loop's throughput over host devices, dtype and chunk, measured together
(issue 12: they interact). Not a test; each point runs in its own process, since the
device count and the dtype must be fixed before JAX starts.

    python -m benchmarks.two_rate_grid [--samples 1000] [--devices 1 2] [--dtypes float64 float32]
        [--chunks 125 250 500 1000] [--repeats 2] [--xla-flags base NAME=VALUE ...] [--rounds 1]

Prints one JSON line per point: compile [s], run [s] (median of the repeats, the batch
program already compiled) and samples/s, and the peak |e| of the batch per joint, so that
a dtype's effect on the figures is seen beside its speed. ``--xla-flags``: each entry one more
setting of the XLA CPU backend per point (``base``: none), and ``--rounds`` passes over all the
points, so that settings alternate in one sitting (this machine's speed drifts).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r'''
import json, os, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", sys.argv[2] == "float64")
import numpy as np
from exjax import montecarlo as mc, simulate as sim
from exjax.config import two_rate_config
n, chunk, reps = int(sys.argv[1]), int(sys.argv[3]), int(sys.argv[4])
cfg = two_rate_config()
model = sim.build_model(cfg)
spec = sim.spec_of(cfg)
t0 = time.perf_counter()
runner = mc.BatchRunner(model, cfg, spec, jax.random.key(0), chunk)
compile_s = time.perf_counter() - t0
times, peak = [], None
for _ in range(reps):
    t = time.perf_counter()
    parts = [runner(s0, min(s0 + runner.padded, n)) for s0 in range(0, n, runner.padded)]
    times.append(time.perf_counter() - t)
    e = np.concatenate([p["max_e"] for p in parts])
    peak = np.rad2deg(np.nanmax(e, axis=0)).round(4).tolist()
run_s = statistics.median(times)
print(json.dumps(dict(devices=len(jax.devices()), dtype=sys.argv[2], chunk=chunk, samples=n,
                      compile_s=round(compile_s, 2), run_s=round(run_s, 2), runs=[round(x, 2) for x in times],
                      samples_per_s=round(n / run_s, 1), peak_e_deg=peak)))
'''


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.two_rate_grid", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--samples", type=int, default=1000, help="samples per timed run")
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2], help="XLA host devices")
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"], help="loop dtypes")
    ap.add_argument("--chunks", type=int, nargs="+", default=[125, 250, 500, 1000], help="samples per batch")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per point (median)")
    ap.add_argument("--xla-flags", nargs="+", default=["base"],
                    help="XLA settings, one per point, each added to the device count without its leading "
                         "dashes (xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_RUNTIME; base: none)")
    ap.add_argument("--rounds", type=int, default=1, help="passes over every point")
    args = ap.parse_args()
    for _ in range(args.rounds):
        for d in args.devices:
            for dtype in args.dtypes:
                for c in args.chunks:
                    for flags in args.xla_flags:
                        extra = "" if flags == "base" else f" --{flags}"
                        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={d}{extra}",
                                   EXJAX_CACHE="off")
                        r = subprocess.run([sys.executable, "-c", CHILD, str(args.samples), dtype, str(c),
                                            str(args.repeats)], env=env, capture_output=True, text=True)
                        ok = r.returncode == 0 and r.stdout.strip()
                        res = json.loads(r.stdout.strip().splitlines()[-1]) if ok else dict(
                            devices=d, dtype=dtype, chunk=c, error=(r.stderr.strip().splitlines() or ["?"])[-1])
                        print(json.dumps(dict(res, xla_flags=flags)), flush=True)


if __name__ == "__main__":
    main()
