"""RK4 with its four stages unrolled (the default) against the same stages as a 4-step
``lax.scan`` (one copy of the plant's derivative in the program instead of four), alternating
in one process (issue 12: compile time is half of a cold first run; not a test).

    python -m benchmarks.rk4_loop_ab [--calls 4] [--samples 500]

Both on the production path (``montecarlo.BatchRunner``, chunks of 250, 2 host devices), no
persistent compilation cache (each program compiles cold), compile apart from run. The scan
form takes the stage input y + c_i dt k_(i-1) with c = (0, 1/2, 1/2, 1) and accumulates
k1 + 2 k2 + 2 k3 + k4 in RK4's own order, so its arithmetic is RK4's. Prints one JSON line:
compile seconds, samples/s per call and their medians, and the largest difference of the
per-sample worst figures between the two.
"""
import argparse
import json
import time

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from exjax import config as C  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import plant  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import Integrator  # noqa: E402


def rk4_scan(fun, y, dt):
    """RK4 as a scan over its four stages; returns (y_next, every stage's aux in order)."""
    tm = jax.tree_util.tree_map
    k0, aux0 = jax.eval_shape(fun, y)
    zeros = tm(lambda s: jnp.zeros(s.shape, s.dtype), k0)

    def stage(carry, cw):
        k_prev, acc = carry
        c, w = cw
        k, aux = fun(tm(lambda u, kk: u + c * kk, y, k_prev))
        return (k, tm(lambda a, kk: a + w * kk, acc, k)), aux

    coef = (jnp.array([0.0, dt / 2, dt / 2, dt]), jnp.array([1.0, 2.0, 2.0, 1.0]))
    (_, acc), auxs = jax.lax.scan(stage, (zeros, zeros), coef)
    y_next = tm(lambda u, a: u + dt / 6 * a, y, acc)
    return y_next, tuple(tm(lambda a, i=i: a[i], auxs) for i in range(4))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=4)
    ap.add_argument("--samples", type=int, default=500)
    args = ap.parse_args()
    cfg = C.Config(**C.TWO_RATE).validate()
    model, spec, key = sim.build_model(cfg), sim.spec_of(cfg), jax.random.key(0)
    unrolled = plant.INTEGRATORS[Integrator.RK4]
    forms = {"unrolled (default)": unrolled, "scan over stages": rk4_scan}
    runners, compile_s = {}, {}
    for name, fn in forms.items():
        plant.INTEGRATORS[Integrator.RK4] = fn
        t = time.perf_counter()
        runners[name] = mc.BatchRunner(model, cfg, spec, key, 250)
        compile_s[name] = time.perf_counter() - t
    plant.INTEGRATORS[Integrator.RK4] = unrolled
    rates = {name: [] for name in forms}
    outs = {}
    for _ in range(args.calls):
        for name, run in runners.items():
            t = time.perf_counter()
            outs[name] = [run(s, min(s + 250, args.samples)) for s in range(0, args.samples, 250)]
            rates[name].append(args.samples / (time.perf_counter() - t))
    a, b = (outs[n] for n in forms)
    diff = {}
    for k in ("max_e", "max_tip_err", "max_cost_ratio"):
        x = np.concatenate([np.asarray(c[k]) for c in a])
        y = np.concatenate([np.asarray(c[k]) for c in b])
        diff[k] = float(np.max(np.abs(x - y) / np.maximum(np.abs(x), 1e-300)))
    print(json.dumps(dict(device=f"{len(jax.devices())} x {jax.devices()[0].device_kind}", compile_s=compile_s,
                          samples_per_s=rates, median={n: float(np.median(r)) for n, r in rates.items()},
                          max_rel_diff=diff)))


if __name__ == "__main__":
    main()
