"""Analyser throughput against the per-sample NumPy loop, in one run on one machine.

    python -m benchmarks.speedup [--structure two_rate|single] [--numpy-samples 3] [--sizes 1000 10000]

Compile time apart; run times are medians of 3; the NumPy loop is
``benchmarks.numpy_baseline.numpy_rollout`` (same plant, sets, min-max and CTC; two-rate: the
observer and CTC at every substep too). ``--structure two_rate`` is the default configuration
(``exjax.config.TWO_RATE``); ``single`` the literal one (the defaults until session 7).
Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from benchmarks.numpy_baseline import numpy_rollout  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import TWO_RATE, Config  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--numpy-samples", type=int, default=3)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--chunk", type=int, default=250)  # the analyser's default
    ap.add_argument("--structure", choices=("two_rate", "single"), default="two_rate")
    args = ap.parse_args()
    two = args.structure == "two_rate"
    cfg = Config(**TWO_RATE) if two else Config()
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    key = jax.random.key(0)
    runner = mc.BatchRunner(model, cfg, spec, key, args.chunk)
    res = dict(structure=args.structure, device=f"{len(jax.devices())} x {jax.devices()[0].device_kind}",
               cores=os.cpu_count(),
               compile_s=runner.compile_s, chunk=args.chunk)
    for n in args.sizes:
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            for s0 in range(0, n, args.chunk):
                runner(s0, min(s0 + args.chunk, n))
            times.append(time.perf_counter() - t0)
        res[f"jax_N{n}_run_s_median3"] = statistics.median(times)
        res[f"jax_N{n}_samples_per_s"] = n / statistics.median(times)
    per = []
    single = jax.jit(sim.rollout, static_argnums=2)
    for i in range(args.numpy_samples):
        s = mc.sample_one(model, cfg, key, i)
        out = single(model, s, spec)
        noise = np.asarray(s.noise) if two else np.asarray(out.q_meas - out.q)
        t0 = time.perf_counter()
        ref = numpy_rollout(model, np.asarray(s.kc), np.asarray(s.rho), noise, np.asarray(s.x0), n_sub=cfg.n_sub,
                            ts=cfg.ts, two_rate=two, elastic=cfg.soil_contact == "elastic",
                            contact_length=float(s.contact_length), rate_strip=cfg.rate_strip)
        per.append(time.perf_counter() - t0)
        # the same computation: the NumPy loop's angles against the JAX rollout's (whole dig)
        res.setdefault("numpy_max_abs_q_diff_deg", []).append(
            float(np.rad2deg(np.abs(ref["q"] - np.asarray(out.q)).max())))
    res["numpy_s_per_sample_median"] = statistics.median(per)
    best = max(res[f"jax_N{n}_samples_per_s"] for n in args.sizes)
    res["speedup_per_sample"] = res["numpy_s_per_sample_median"] * best
    print(json.dumps(res))


if __name__ == "__main__":
    main()
