"""How the payload error grows with the payload over random samples: what A68's premise
|dm| <= c m + d was read off (a diagnostic, not a guarantee).

    python -m benchmarks.payload_error_profile [--samples 1000] [--seed 149] [--out FILE.json]

Per control period of each sample of the default: the largest |true - estimated payload|
over its substeps against the true payload at the period's start (a lower bound on the
period's payloads: the payload never decreases), and for each slope c the d that every
period needs, max (|dm| - c m). Session 28, seed 149 (not a tightness seed), ``--before-a68``:
docs/results/payload_error_vs_payload_s149_s28.json. About 40 s on 2 CPU cores.
"""
from __future__ import annotations

import argparse
import json

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import two_rate_config  # noqa: E402

SLOPES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.payload_error_profile", description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000, help="random samples, a multiple of 250")
    ap.add_argument("--seed", type=int, default=149)
    ap.add_argument("--before-a68", action="store_true", help="without A68's premise (the loop it was read off)")
    ap.add_argument("--out", default=None, help="also write the results to this JSON file")
    args = ap.parse_args()
    if args.samples < 250 or args.samples % 250:
        ap.error("--samples must be a positive multiple of 250")
    cfg = two_rate_config(**(dict(payload_error_affine=()) if args.before_a68 else {}))
    model, spec, key = sim.build_model(cfg), sim.spec_of(cfg), jax.random.PRNGKey(args.seed)
    run = jax.jit(jax.vmap(lambda i: (lambda o: (o.payload_err_peak, o.payload))(
        sim.rollout(model, mc.sample_one(model, cfg, key, i, spec), spec))))
    parts = [tuple(map(np.asarray, run(jnp.arange(s, s + 250)))) for s in range(0, args.samples, 250)]
    peak, m = (np.concatenate([p[i] for p in parts]) for i in (0, 1))
    ok = np.all(np.isfinite(peak), axis=1) & np.all(np.isfinite(m), axis=1)
    peak, m = peak[ok], m[ok]
    heavy = m >= 500.0
    out = dict(samples=args.samples, seed=args.seed, payload_error_affine=list(cfg.payload_error_affine),
               failed_samples=int((~ok).sum()), max_abs_dm_kg=float(peak.max()),
               max_true_payload_kg=float(m.max()), max_dm_over_m_at_m_ge_500kg=float((peak[heavy] / m[heavy]).max()),
               d_needed_kg={f"{c:g}": float((peak - c * m).max()) for c in SLOPES})
    print(json.dumps(out, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
