"""Cost of one plant derivative inside a vmapped RK4 scan, against the batch per device (not a test).

    python -m benchmarks.plant_derivative [--batches 50 250 1000 4000] [--steps 2000] [--layouts major minor]
        [--out FILE.json]

The two-rate default's plant (the elastic contact, the payload front) under a PD law plus a
swinging torque, 2 XLA host devices, float64; wall nanoseconds per sample and derivative (4 per RK4
step), median of 5 warm calls. If the time per derivative falls with the batch, the loop is
bound by XLA's per-kernel overhead and larger chunks would pay; if it stays flat, by the
kernels' own arithmetic.

``--layouts``: ``major`` (the loop's: ``vmap`` outside the scan, so the carry is batch-major,
(batch, 3)) and ``minor`` (session 32: the scan outside, ``vmap`` of one substep inside it with
the batch as every array's last axis, (3, batch), so that elementwise work runs along samples).
Both compute the same numbers; ``minor`` was 7-16 % slower (2 host devices: 182 against 195 ns
at 250 per call, 137 against 158 at 1000; ``docs/results/plant_layout_s32.json``).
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


def program(model, cfg, spec, steps: int, layout: str = "major"):
    key = jax.random.key(0)

    def setup(i):
        s = mc.sample_one(model, cfg, key, i)
        arm, soil = loop.true_arm(model, s), loop.true_soil(model, s)
        return s, arm, soil, plant.initial_state(arm, model.ref.q[0] - s.x0[:, 0], model.ref.qd[0])

    def sub(s, arm, soil, y, j):
        # a PD law about the plan's first pose plus a swinging torque: an open-loop torque (the
        # benchmark until session 32) loses the arm within 1000 steps on today's plant
        tau = 1e6 * (model.ref.q[0] - y.q) - 1e5 * y.qd + 1e5 * jnp.sin(0.01 * j + jnp.arange(3.0))
        y1, (qdd, *_) = plant.step(arm, soil, model.knots_x, s.kc, s.rho, y, tau, spec.ts / spec.n_sub,
                                   spec.integrator, 1, spec.payload_model, spec.soil_contact)
        return y1, qdd[2]

    def major(idx):
        def one(i):
            s, arm, soil, y = setup(i)
            y, out = jax.lax.scan(lambda yy, j: sub(s, arm, soil, yy, j), y, jnp.arange(steps))
            return y.q.sum() + out.sum()

        return jax.vmap(one)(idx)

    def minor(idx):
        last = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), jax.vmap(setup)(idx))
        s, arm, soil, y = last
        f = jax.vmap(sub, in_axes=(-1, -1, -1, -1, None), out_axes=(-1, -1))
        y, out = jax.lax.scan(lambda yy, j: f(s, arm, soil, yy, j), y, jnp.arange(steps))
        return y.q.sum(0) + out.sum(0)

    return jax.jit({"major": major, "minor": minor}[layout])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[50, 250, 1000, 4000])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--layouts", nargs="+", choices=("major", "minor"), default=["major"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = Config(**TWO_RATE).validate()
    model, spec = sim.build_model(cfg), sim.spec_of(cfg)
    sharding = NamedSharding(Mesh(np.array(jax.devices()), ("b",)), PartitionSpec("b"))
    rows = []
    for b in args.batches:
        idx = jax.device_put(jnp.arange(b), sharding)
        for layout in args.layouts:
            t0 = time.perf_counter()
            f = program(model, cfg, spec, args.steps, layout).lower(idx).compile()
            compile_s = time.perf_counter() - t0
            if not np.all(np.isfinite(np.asarray(f(idx)))):  # a lost state would time nothing real
                raise SystemExit(f"batch {b}: a non-finite state; shorten --steps")
            runs = []
            for _ in range(5):
                t0 = time.perf_counter()
                jax.block_until_ready(f(idx))
                runs.append(time.perf_counter() - t0)
            ns = float(np.median(runs)) / (b * args.steps * 4) * 1e9
            rows.append(dict(batch=b, layout=layout, compile_s=compile_s, run_s=runs, ns_per_derivative=ns))
            print(f"batch {b:5d} {layout}: {ns:6.1f} ns per sample and derivative (compile {compile_s:.1f} s)",
                  flush=True)
    res = dict(what=__doc__.split("\n")[0], devices=len(jax.devices()), device=jax.devices()[0].device_kind,
               steps=args.steps, rows=rows)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
