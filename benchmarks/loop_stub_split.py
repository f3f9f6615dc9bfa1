"""Where the two-rate loop's time goes, by stubbing one stage at a time (issue 12; timing only,
the stubbed runs' results mean nothing).

    python -m benchmarks.loop_stub_split [VARIANT ...]

Each variant replaces one stage of the 1 ms inner loop by a trivial one of the same shapes
and compiles the production path (``montecarlo.BatchRunner``, chunks of 250, 2 host
devices); then 3 calls of each alternate in one sitting, compile apart. Variants:
``free_plant`` (the plant's integrator step: one Euler update, no derivative),
``cheap_ctc`` (computed torque at the estimate), ``cheap_record`` (the monitor's per-substep
record), ``cheap_depths`` (A63's depth samples), ``plan_payload`` (the plan's payload instead
of the estimate along the observer's path). Prints samples/s per variant (median of 3).
"""
import dataclasses
import json
import sys
import time

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from exjax import config as C  # noqa: E402
from exjax import loop, monitor, plant  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import PayloadEstimate  # noqa: E402

ORIG = dict(ctc=loop._ctc, rec=monitor.substep, depths=loop.sample_depths, step=plant.step)


def free_step(arm, soil, knots_x, kc, rho, y, tau, dt, *a, **k):
    qdd = tau * 1e-9
    return y._replace(q=y.q + dt * y.qd, qd=y.qd + dt * qdd), (qdd, tau * 0.0, y.q[:2], jnp.stack([qdd, qdd]))


def cheap_ctc(model, spec, i, qh, qdh, a, m):
    return 1e3 * a + qh


def cheap_record(model, spec, arm, y, i, a, qdd, qdd_range, tl, tip_i, tau, m_use, th_i, thd_i, da, s_hat):
    z = jnp.abs(a - qdd)
    return z, z, z, z + s_hat, tau, tl, a, z, jnp.sum(z), jnp.stack([z, z]), jnp.stack([z] * 5)


def cheap_depths(model, q_meas, th, thd, a, m_bound, dt):
    return jnp.stack([q_meas[0], th[1]])


VARIANTS = {"base": ({}, {}), "free_plant": ({}, dict(step=free_step)), "cheap_ctc": ({}, dict(ctc=cheap_ctc)),
            "cheap_record": ({}, dict(rec=cheap_record)), "cheap_depths": ({}, dict(depths=cheap_depths)),
            "plan_payload": (dict(payload_estimate=PayloadEstimate.PLAN), {})}


def patch(p):
    loop._ctc, monitor.substep = p.get("ctc", ORIG["ctc"]), p.get("rec", ORIG["rec"])
    loop.sample_depths, plant.step = p.get("depths", ORIG["depths"]), p.get("step", ORIG["step"])


def main():
    sel = sys.argv[1:] or list(VARIANTS)
    unknown = [v for v in sel if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"benchmarks.loop_stub_split: unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    cfg = C.Config(**C.TWO_RATE).validate()
    model, spec, key = sim.build_model(cfg), sim.spec_of(cfg), jax.random.key(0)
    runners, compile_s = {}, {}
    for name in sel:
        changes, stubs = VARIANTS[name]
        patch(stubs)
        t = time.perf_counter()
        runners[name] = mc.BatchRunner(model, cfg, dataclasses.replace(spec, **changes), key, 250)
        compile_s[name] = time.perf_counter() - t
    patch({})
    rates = {name: [] for name in sel}
    for _ in range(3):
        for name in sel:
            t = time.perf_counter()
            runners[name](0, 250)
            rates[name].append(250 / (time.perf_counter() - t))
    print(json.dumps(dict(device=f"{len(jax.devices())} x {jax.devices()[0].device_kind}", compile_s=compile_s,
                          samples_per_s=rates, median=({n: float(np.median(r)) for n, r in rates.items()}))))


if __name__ == "__main__":
    main()
