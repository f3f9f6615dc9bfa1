"""What a payload-error premise that grows with the payload buys Omega_eta (issue 11): the
diagnostic that led to A68's stated premise, kept to show the trade.

    python -m benchmarks.payload_premise_probe [--out FILE.json]

With the constant premise alone (``payload_error_affine = ()``, as before session 28) the
payload part of Omega_eta is 1.1 pe_k max_m g_k(m) (``payload.payload_mismatch_bound``): the
period's premise pe_k (1200 kg, A54/A56) times the worst, over the true payload m on the
grid, of what one kg of payload error does to a - qdd. With |dm| <= min(pe_k, c m + d) it is
1.1 max_m min(pe_k, c m + d) g_k(m), here on the grid points (the code takes each cell's
heavier end, which is larger). Prints both per joint (max over the dig) for a few (c, d),
checks that the first reproduces the code's own part exactly, and gives the code's part at
the default's stated (0.9, 100 kg) (A68). Seed 0's 10^4 default samples: |dm| at most 545 kg,
at most 0.45 of the final payload; the soil density's range alone gives c = (1900 - 1750) /
1600 = 0.09.
"""
from __future__ import annotations

import argparse
import json

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exjax import disturbance as dist  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import two_rate_config  # noqa: E402
from exjax.payload import N_MASS  # noqa: E402

VARIANTS = ((0.125, 500.0), (0.2, 400.0), (0.3, 300.0), (0.45, 0.0), (0.45, 100.0), (0.9, 100.0))


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.payload_premise_probe", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="also write the results to this JSON file")
    args = ap.parse_args()
    stated = two_rate_config()
    cfg = two_rate_config(payload_error_affine=())  # the constant premise alone
    arm = sim.arms_of(cfg)
    ref, idx, _ = sim.reference(cfg, arm)
    q, qd = (np.asarray(a)[idx] for a in (ref.q, ref.qd))
    model = sim.build_model(cfg)
    pe, m_nom = np.asarray(model.bounds.payload_error), np.asarray(model.ref.payload)
    n, ns = cfg.n_steps, cfg.n_sub
    masses = np.linspace(0.0, float(dist.payload_grid(m_nom, cfg)[-1]), N_MASS)  # the code's own grid
    gs = np.stack([dist.window_max(np.asarray(dist._payload_gain(
        arm, q[: n * ns], qd[: n * ns], jnp.asarray([m]), jnp.asarray(cfg.accel_bound),
        True))[0].reshape(n, ns, 3).max(axis=1),
        cfg.eta_window) for m in masses])  # (masses, n_steps, 3)
    now = 1.1 * pe[:, None] * gs.max(0)
    code = np.asarray(dist.payload_mismatch_bound(arm, q, qd, m_nom, pe, cfg, structured=True))
    out = dict(masses_kg=masses.tolist(), premise_now_kg=float(pe.max()), part_now_max=now.max(0).tolist(),
               reproduces_the_code_to=float(np.max(np.abs(now - code))), variants={})
    for c, d in VARIANTS:
        v = 1.1 * np.max(np.minimum(pe[None, :], c * masses[:, None] + d)[:, :, None] * gs, axis=0)
        out["variants"][f"c={c:g}, d={d:g} kg"] = dict(part_max=v.max(0).tolist(),
                                                       over_now=(v.max(0) / now.max(0)).tolist())
    code_stated = np.asarray(dist.payload_mismatch_bound(arm, q, qd, m_nom, pe, stated, structured=True))
    out["code_at_the_stated_premise"] = dict(payload_error_affine=list(stated.payload_error_affine),
                                             part_max=code_stated.max(0).tolist(),
                                             over_now=(code_stated.max(0) / now.max(0)).tolist())
    print(json.dumps(out, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
