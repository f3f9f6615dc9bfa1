"""The loop with the rigid-body terms in closed form (``dynamics.mass_matrix``,
``dynamics.coriolis_gravity``, session 25) against the centre-of-mass Jacobian form they
replaced, alternating in one process (issue 12; not a test).

    python -m benchmarks.rigid_body_ab [--calls 5]

The Jacobian form: D = sum_i m_i Jv_i^T Jv_i + I_i Jw_i^T Jw_i contracted from
``kinematics.com_jacobians``, and C qd + G = sum_i m_i Jv_i^T (a_i + g e_z) in one contraction
(the code before session 25). Both are swapped in for the plant and the computed torque; the
production path (``montecarlo.BatchRunner``, chunks of 250, 2 host devices), compile apart.
Prints one JSON line: samples/s per call and the medians.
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
from exjax import dynamics as dyn  # noqa: E402
from exjax import kinematics as kin  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402


def mass_matrix_jacobian(arm, q, payload=0.0):
    jv, jw = kin.com_jacobians(arm, q), kin.angular_jacobians()
    m = arm.mass.at[2].add(payload)
    return jnp.einsum("i,iak,ial->kl", m, jv, jv) + jnp.einsum("i,ik,il->kl", arm.inertia, jw, jw)


def coriolis_gravity_jacobian(arm, q, qd, payload=0.0):
    acc = dyn._centripetal(arm, q, qd) + jnp.stack([jnp.zeros_like(arm.gravity), arm.gravity])
    return jnp.einsum("i,iak,ia->k", arm.mass.at[2].add(payload), kin.com_jacobians(arm, q), acc)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=5)
    args = ap.parse_args()
    cfg = C.Config(**C.TWO_RATE).validate()
    model, spec, key = sim.build_model(cfg), sim.spec_of(cfg), jax.random.key(0)
    closed = (dyn.mass_matrix, dyn.coriolis_gravity)
    forms = {"jacobian (before)": (mass_matrix_jacobian, coriolis_gravity_jacobian), "closed (after)": closed}
    runners, compile_s = {}, {}
    for name, (mm, cg) in forms.items():
        dyn.mass_matrix, dyn.coriolis_gravity = mm, cg
        t = time.perf_counter()
        runners[name] = mc.BatchRunner(model, cfg, spec, key, 250)
        compile_s[name] = time.perf_counter() - t
    dyn.mass_matrix, dyn.coriolis_gravity = closed
    rates = {name: [] for name in forms}
    for _ in range(args.calls):
        for name, run in runners.items():
            t = time.perf_counter()
            run(0, 250)
            rates[name].append(250 / (time.perf_counter() - t))
    print(json.dumps(dict(device=f"{len(jax.devices())} x {jax.devices()[0].device_kind}", compile_s=compile_s,
                          samples_per_s=rates, median={n: float(np.median(r)) for n, r in rates.items()})))


if __name__ == "__main__":
    main()
