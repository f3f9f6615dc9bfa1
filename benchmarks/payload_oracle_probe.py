"""Probe (session 31): what would the estimator's Omega_eta gain from knowing the true payload?
An oracle, NOT a sound bound: it sizes a lever before anyone derives it (issue 11, item 2).

    python -m benchmarks.payload_oracle_probe [--samples 500] [--seed 31] [--out FILE.json]

The period's payload part (A70) lets the true payload lie anywhere in [0, cap] within the
1200 kg premise of the model's payload, so after lift-out it pairs an estimate of ~1100 kg with
an empty bucket, where |D(m)^-1| is largest. A derived interval on the true payload (from the
period's angle samples, the depth bounds and the density's range: the front model, A55, makes
the payload rho b times the area cut below the teeth' path) would exclude that. Before building
one, this probe grants the estimator an oracle: the true payload in [lo (1 - r) - d, hi (1 + r) + d],
[lo, hi] the model's payloads over the period, for r = 0.5, 0.25, 0.1 (d = 30 kg); cells of the
payload grid outside get no payload error. Each variant is its own batch program (the loop's
``eta_period.period_bound`` patched at trace time), on the same samples; the loop's payload
premise column then reads |m - m_use| / (r m_use + d): ``oracle_premise_max`` <= 1 would say the
oracle's interval held (per substep, approximately) on these samples; above 1 the oracle narrowed more
than a true interval of that width could, and its gain is an upper estimate (session 31: 1.47 / 2.73 /
5.46 at r = 0.5 / 0.25 / 0.1).
"""
from __future__ import annotations

import argparse
import json
import time

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exjax import eta_period, monitor  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import two_rate_config  # noqa: E402
from exjax.records import PREMISES  # noqa: E402

D_KG = 30.0
KEYS = ("step_eta", "step_eta_halfwidth", "max_premise_ratios", "containment_violations_premise")


def oracle(r):
    """(period_bound, payload_premise) with the oracle interval of half-width r (None: the code's)."""
    base_pb, base_pp = eta_period.period_bound, monitor.payload_premise
    if r is None:
        return base_pb, base_pp

    def period_bound(bounds, w_prior, k, alpha, sums, depths=None, payload_range=None):
        cells = bounds.post_payload
        lo, hi = payload_range
        m_lo, m_hi = jnp.maximum(lo * (1 - r) - D_KG, 0.0), hi * (1 + r) + D_KG
        ma, mb = cells.masses[:-1], cells.masses[1:]
        reach = jnp.maximum(jnp.minimum(mb, m_hi) - lo, hi - jnp.maximum(ma, m_lo))
        post = jnp.where((mb >= m_lo) & (ma <= m_hi), jnp.minimum(cells.prem[k], jnp.maximum(reach, 0.0)), 0.0)
        cand = eta_period.candidate(bounds, k, alpha, depths) - eta_period.payload_relief(cells, k, alpha, post)
        return eta_period.narrowed(bounds, w_prior, k, cand, sums)

    def payload_premise(b, k, m_true, m_use):
        ratio = jnp.abs(m_true - m_use) / (r * m_use + D_KG)
        return base_pp(b, k, m_true, m_use).at[1:].set(ratio)

    return period_bound, payload_premise


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.payload_oracle_probe", description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = two_rate_config()
    model, spec, key = sim.build_model(cfg), sim.spec_of(cfg), jax.random.key(args.seed)
    originals = eta_period.period_bound, monitor.payload_premise
    res = dict(samples=args.samples, seed=args.seed, d_kg=D_KG, variants={})
    hw = {}
    for r in (None, 0.5, 0.25, 0.1):
        eta_period.period_bound, monitor.payload_premise = oracle(r)
        t0 = time.perf_counter()
        run = mc.BatchRunner(model, cfg, spec, key, 250)
        eta_period.period_bound, monitor.payload_premise = originals
        outs = [run(s, min(s + 250, args.samples)) for s in range(0, args.samples, 250)]
        o = {k: np.concatenate([x[k] for x in outs]) for k in KEYS}
        name = "code (A70)" if r is None else f"oracle r={r:g}"
        hw[name] = o["step_eta_halfwidth"].max(0).astype(float)  # (n, 3): any sample's largest, per step
        v = dict(seconds=time.perf_counter() - t0,
                 containment_violations=int(o["containment_violations_premise"].sum()),
                 sets_halfwidth_max=hw[name].max(0).tolist(),
                 halfwidth_over_largest_eta_median=np.median(hw[name] / o["step_eta"].max(0), axis=0).tolist())
        if r is not None:
            v["oracle_premise_max"] = float(o["max_premise_ratios"][:, PREMISES.index("payload_error")].max())
            v["over_code_median"] = np.median(hw[name] / hw["code (A70)"], axis=0).tolist()
            v["over_code_min"] = (hw[name] / hw["code (A70)"]).min(0).tolist()
        res["variants"][name] = v
        print(name, json.dumps({k: np.round(x, 3).tolist() if isinstance(x, list) else x for k, x in v.items()}),
              flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
