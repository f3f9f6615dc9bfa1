"""Probe (session 32): would the estimator's Omega_eta gain from bounding the inner observer's part
by the periods' own mismatch bounds M' instead of the a-priori M? A sizing probe (issue 11, item 2).

    python -m benchmarks.observer_history_probe [--samples 250] [--seed 32] [--out FILE.json]

The observer's part of eta, |Kp eps0 + Kv eps1|, is bounded a priori by the smaller of the stated
box Kp E0 + Kv E1 and its l1 bound driven by the a-priori M and the noise (``observer.observer_pad``,
``disturbance._pad_structured``). After each period the estimator knows that period's M' <= M
(A60, A63, A70; the monitor checks |a - qdd| <= M' at every substep), so the same l1 bound driven by
the history of M' would be sound on the same premises. This probe takes each sample's M' from its
sets' half-width (half-width minus the a-priori observer part; exact where M' narrowed M, M where
not), evaluates that bound per period, and reports what the sets' half-width would become with it,
per step as any sample's largest, and the median over steps of that half-width over the largest
|eta| of any sample at the step: on the random samples, and with |eta| floored at the observer part's
noise-only l1 bound (which the constructed worst-case noise reaches, ``exjax.worst_noise``), the
stand-in for a run with searched and constructed realisations. It also prints the l1 gains that set
where the derived bound can beat the box: per unit of |m| and, from the noise, in rad/s^2.
"""
from __future__ import annotations

import argparse
import json

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from exjax import montecarlo as mc  # noqa: E402
from exjax import observer as obs_mod  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import two_rate_config  # noqa: E402

JOINTS = ("boom", "stick", "bucket")


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.observer_history_probe",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=250)
    ap.add_argument("--seed", type=int, default=32)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.samples < 1:
        raise SystemExit("--samples must be at least 1")
    cfg = two_rate_config()
    model, spec = sim.build_model(cfg), sim.spec_of(cfg)
    b, ns, dt = model.bounds, cfg.n_sub, cfg.ts / cfg.n_sub
    hi, lo, m_apr = (np.asarray(x) for x in (b.eta_hi, b.eta_lo, b.mismatch_bound))
    obs_apr = (hi - lo) / 2 - m_apr  # (n, 3) the a-priori observer part
    kp, kv = jnp.asarray(model.ctrl.gains.kp), jnp.asarray(model.ctrl.gains.kv)
    g_n, g_m = (np.asarray(x) for x in obs_mod.l1_gains(b.obs_resp, kp, kv, dt))
    noise_part = g_n * np.asarray(model.ctrl.noise)
    run = mc.BatchRunner(model, cfg, spec, jax.random.key(args.seed), 250)
    outs = [run(s, min(s + 250, args.samples)) for s in range(0, args.samples, 250)]
    hw = np.concatenate([o["step_eta_halfwidth"] for o in outs])  # (S, n, 3)
    eta = np.concatenate([o["step_eta"] for o in outs]).max(0)  # (n, 3)
    m_post = hw - obs_apr[None]
    pad = jax.jit(jax.vmap(lambda m: obs_mod.observer_pad(b.obs_resp, kp, kv, jnp.repeat(m, ns, axis=0),
                                                          model.ctrl.noise, b.eps0, dt).reshape(-1, ns, 3).max(axis=1)))
    obs_hist = np.minimum(obs_apr[None], np.asarray(pad(jnp.asarray(m_post))))
    hw_new = hw - (obs_apr[None] - obs_hist)
    h_old, h_new = hw.max(0), hw_new.max(0)
    box = obs_apr.max(0)
    res = dict(samples=args.samples, seed=args.seed, l1_gain_per_unit_m=g_m.tolist(), noise_part=noise_part.tolist(),
               box=box.tolist(), m_below_which_derived_beats_box=((box - noise_part) / g_m).tolist(),
               m_post_largest_percentiles_10_50_90={j: np.percentile(m_post.max(0)[:, i], [10, 50, 90]).tolist()
                                                   for i, j in enumerate(JOINTS)})
    steps = slice(1, None)
    for name, e in (("random", eta), ("eta floored at the noise-only bound", np.maximum(eta, noise_part[None]))):
        res[name] = dict(ratio_median_code=np.median(h_old[steps] / e[steps], 0).tolist(),
                         ratio_median_history=np.median(h_new[steps] / e[steps], 0).tolist())
    res["halfwidth_new_over_code"] = dict(median=np.median(h_new / h_old, 0).tolist(),
                                          min=(h_new / h_old).min(0).tolist(),
                                          steps_narrowed=((h_new / h_old) < 0.999).mean(0).tolist())
    print(json.dumps(res, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
