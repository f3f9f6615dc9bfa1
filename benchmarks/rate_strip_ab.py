"""Probe (sessions 18, 19): samples/s of the default two-rate loop without the period's 1 ms
samples in the estimator, with A61's e_dot cut alone, with A63's depths as well (the default
since session 19), and with A62's slabs too; compile apart, the variants alternating in one
sitting, the analyser's sharded batch (``montecarlo.BatchRunner``).

    python -m benchmarks.rate_strip_ab [--samples 500] [--chunk 250] [--repeats 3] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import TWO_RATE, Config  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    off = dict(soil_shift=False)  # A71 (the default since session 37) needs A63's depth samples
    variants = {"none": (dict(rate_strip=False, sample_slabs=False, **off), {}),  # (Config, LoopSpec changes)
                "A61": (dict(rate_strip=True, sample_slabs=False, **off), dict(depth_samples=False)),
                "A61+A63": (dict(rate_strip=True, sample_slabs=False, **off), {}),
                "A61+A63+A71": (dict(rate_strip=True, sample_slabs=False), {}),
                "A61+A62+A63": (dict(rate_strip=True, sample_slabs=True, **off), {})}
    key = jax.random.key(0)
    runners, res = {}, dict(device=f"{len(jax.devices())} x {jax.devices()[0].device_kind}", samples=args.samples,
                            chunk=args.chunk, compile_s={}, samples_per_s={})
    for name, (kw, spec_kw) in variants.items():
        cfg = dataclasses.replace(Config(**TWO_RATE), **kw).validate()
        spec = dataclasses.replace(sim.spec_of(cfg), **spec_kw)
        runners[name] = mc.BatchRunner(sim.build_model(cfg), cfg, spec, key, args.chunk)
        res["compile_s"][name] = runners[name].compile_s
    for _ in range(args.repeats):
        for name, run in runners.items():
            t0 = time.perf_counter()
            for s0 in range(0, args.samples, args.chunk):
                run(s0, min(s0 + args.chunk, args.samples))
            res["samples_per_s"].setdefault(name, []).append(args.samples / (time.perf_counter() - t0))
    res["median_samples_per_s"] = {k: statistics.median(v) for k, v in res["samples_per_s"].items()}
    print(json.dumps(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
