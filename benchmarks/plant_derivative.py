"""Cost of one plant derivative inside a vmapped RK4 scan, against the batch per device (not a test).

    python -m benchmarks.plant_derivative [--batches 50 250 1000 4000] [--steps 2000] [--out FILE.json]

The two-rate default's plant (the elastic contact, the payload front) under a fixed torque
profile, 2 XLA host devices, float64; wall nanoseconds per sample and derivative (4 per RK4
step), median of 5 warm calls. If the time per derivative falls with the batch, the loop is
bound by XLA's per-kernel overhead and larger chunks would pay; if it stays flat, by the
kernels' own arithmetic.
"""
from __future__ import annotations

import argparse
import json
import os
import time

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from exjax import loop  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import plant  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import TWO_RATE, Config  # noqa: E402


def program(model, cfg, spec, steps: int):
    key = jax.random.key(0)

    def one(i):
        s = mc.sample_one(model, cfg, key, i)
        arm, soil = loop.true_arm(model, s), loop.true_soil(model, s)
        y = plant.initial_state(arm, model.ref.q[0] - s.x0[:, 0], model.ref.qd[0])

        def body(y, j):
            tau = 1e5 * jnp.sin(0.01 * j + jnp.arange(3.0))
            y1, (qdd, *_) = plant.step(arm, soil, model.knots_x, s.kc, s.rho, y, tau, spec.ts / spec.n_sub,
                                       spec.integrator, 1, spec.payload_model, spec.soil_contact)
            return y1, qdd[2]

        y, out = jax.lax.scan(body, y, jnp.arange(steps))
        return y.q.sum() + out.sum()

    return jax.jit(jax.vmap(one))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[50, 250, 1000, 4000])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = Config(**TWO_RATE).validate()
    model, spec = sim.build_model(cfg), sim.spec_of(cfg)
    sharding = NamedSharding(Mesh(np.array(jax.devices()), ("b",)), PartitionSpec("b"))
    rows = []
    for b in args.batches:
        idx = jax.device_put(jnp.arange(b), sharding)
        t0 = time.perf_counter()
        f = program(model, cfg, spec, args.steps).lower(idx).compile()
        compile_s = time.perf_counter() - t0
        if not np.all(np.isfinite(np.asarray(f(idx)))):  # a state lost to the open-loop torque would time nothing real
            raise SystemExit(f"batch {b}: a non-finite state; shorten --steps")
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(f(idx))
            runs.append(time.perf_counter() - t0)
        ns = float(np.median(runs)) / (b * args.steps * 4) * 1e9
        rows.append(dict(batch=b, compile_s=compile_s, run_s=runs, ns_per_derivative=ns))
        print(f"batch {b:5d}: {ns:6.1f} ns per sample and derivative (compile {compile_s:.1f} s)", flush=True)
    res = dict(what=__doc__.split("\n")[0], devices=len(jax.devices()), device=jax.devices()[0].device_kind,
               steps=args.steps, rows=rows)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
