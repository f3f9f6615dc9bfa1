"""Compile and run time of one rollout and of a vmapped batch (not a test).

    python -m benchmarks.rollout_timing [--batch 1000] [--structure single|two_rate]
"""
from __future__ import annotations

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import TWO_RATE, Config  # noqa: E402


def timed(f, *a):
    t = time.perf_counter()
    jax.block_until_ready(f(*a))
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--structure", default="single")
    ap.add_argument("--controller", default="paper")
    args = ap.parse_args()
    kw = TWO_RATE if args.structure == "two_rate" else {}
    cfg = Config(controller=args.controller, **kw)
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    key = jax.random.key(0)
    one = jax.jit(sim.rollout, static_argnums=2)
    s = mc.sample_one(model, cfg, key, 0)
    t0 = time.perf_counter()
    lowered = one.lower(model, s, spec).compile()
    c1 = time.perf_counter() - t0
    r1 = min(timed(lowered, model, s) for _ in range(3))
    batch = jax.vmap(lambda i: mc.sample_one(model, cfg, key, i))(jnp.arange(args.batch))
    vb = jax.jit(jax.vmap(sim.rollout, (None, 0, None)), static_argnums=2)
    t0 = time.perf_counter()
    lb = vb.lower(model, batch, spec).compile()
    cb = time.perf_counter() - t0
    rb = sorted(timed(lb, model, batch) for _ in range(3))[1]
    print(json.dumps(dict(device=str(jax.devices()[0].device_kind), structure=args.structure,
                          controller=args.controller, one_compile_s=c1, one_run_s=r1, batch=args.batch,
                          batch_compile_s=cb, batch_run_s_median3=rb, samples_per_s=args.batch / rb)))


if __name__ == "__main__":
    main()
