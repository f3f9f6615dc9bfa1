"""Probe (session 36): does the constructed noise find larger |eta| when it also aims the inner
observer's rate error so that the estimated tip velocity turns against the true one? A sizing probe
of the adversary (issue 11: the ratios are over the worst found, random and adversarial).

    python -m benchmarks.relay_probe [--samples 1000] [--seed 191] [--out FILE.json]
    python -m benchmarks.relay_probe --trace [--seed 191] [--index 3] [--out FILE.json]

The soil part of Omega_eta is the mismatch of the plant's cutting force and the computed torque's
estimate of it, taken in any direction: it is attained where the estimated tip velocity, whose
direction the estimate takes (soil_ff = estimated), points against the true one (docs/estimator.md,
"The structured method"). The worst-case noise aims the observer's part of eta, e and e_dot, none of
them this reversal. ``worst_noise_from(relay=True)`` adds, at every control step in the cut and per
joint, the base sample worst in |eta_j| there with every joint's rate error driven to its noise-only
extreme at that substep, the signs from the plan's tip velocity (``worst_noise.relay_signs``). This
probe runs ``studies.worst_case`` with the constructed noise alone, as the code does it and with the
relay patterns, on the same random samples, and prints the tightness and the searched worst of each.
``--trace``: one random sample, and the same with the relay aimed at mid-period of four control steps
in the cut, traced at each target substep: the true and the estimated tip velocity and the cosine of
their angle, the observer's rate error, eta, the load torque and the soil part of a - qdd.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import tempfile

import jax
import numpy as np

from benchmarks.eta_sign_probe import KEYS, run

WORST = ("eta", "premise_mismatch", "premise_observer_rate", "observer", "boom", "stick", "bucket")


def trace(seed, index, steps=(15, 22, 30, 38)):
    """{step: {base, relay: what the docstring lists}} for sample ``index`` of ``seed``."""
    from exjax import kinematics as kin
    from exjax import montecarlo as mc
    from exjax import simulate as sim
    from exjax import worst_noise as wn
    from exjax.config import two_rate_config

    jax.config.update("jax_enable_x64", True)  # as the studies run
    cfg = two_rate_config()
    model, spec = sim.build_model(cfg), sim.spec_of(cfg)
    ns, dt = spec.n_sub, spec.ts / spec.n_sub
    base = jax.tree_util.tree_map(np.asarray, jax.jit(lambda i: mc.sample_one(model, cfg, jax.random.key(seed),
                                                                              i, spec))(index))
    taps = wn.rate_taps(cfg.observer_alpha, cfg.observer_beta, dt, spec.n_steps * ns)
    steps = [k for k in steps if np.asarray(model.ref.in_cut)[k * ns:(k + 1) * ns].any()]
    reals = [base]
    for k in steps:
        t = k * ns + ns // 2
        sg = wn.relay_signs(kin.tip_jacobian(model.arm_nom, model.ref.q[t]), model.ref.qd[t])
        reals.append(dataclasses.replace(base, noise=wn.construct(base.noise, taps, np.full(3, t), sg,
                                                                  np.asarray(model.noise_true))))
    batch = jax.tree_util.tree_map(lambda *a: np.stack(a), *reals)
    o = jax.jit(jax.vmap(lambda x: sim.rollout(model, x, dataclasses.replace(spec, diagnostics=True))))(batch)
    flat = {k: np.asarray(getattr(o, k)).reshape(len(reals), -1, *np.asarray(getattr(o, k)).shape[3:])
            for k in ("eps_sub", "eta_sub", "tau_load_sub", "e_sub", "edot_sub")}
    out = {}
    for n, k in enumerate(steps, 1):
        t, row = k * ns + ns // 2, {}
        for lab, r in (("base", 0), ("relay", n)):
            q = np.asarray(model.ref.q[t]) - flat["e_sub"][r, t]
            qd = np.asarray(model.ref.qd[t]) - flat["edot_sub"][r, t]
            eps = flat["eps_sub"][r, t]
            v = np.asarray(kin.tip_jacobian(model.arm_nom, q)) @ qd
            vh = np.asarray(kin.tip_jacobian(model.arm_nom, q + eps[0])) @ (qd + eps[1])
            row[lab] = dict(tip_speed=float(np.linalg.norm(v)), tip_speed_est=float(np.linalg.norm(vh)),
                            cos=float(v @ vh / (np.linalg.norm(v) * np.linalg.norm(vh))),
                            rate_err_deg_s=np.rad2deg(eps[1]).round(2).tolist(),
                            eta=flat["eta_sub"][r, t].round(2).tolist(),
                            eta_period_peak=np.abs(flat["eta_sub"][r, k * ns:(k + 1) * ns]).max(0).round(2).tolist(),
                            load_torque_kNm=(flat["tau_load_sub"][r, t] / 1e3).round(2).tolist(),
                            m_soil_period_peak=np.asarray(o.m_soil_peak)[r, k].round(2).tolist())
            print(k, lab, json.dumps(row[lab]), flush=True)
        out[k] = row
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=191)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    ap.add_argument("--trace", action="store_true", help="trace one sample with and without the relay")
    ap.add_argument("--index", type=int, default=3, help="the sample --trace takes")
    a = ap.parse_args()
    if a.trace:
        res = dict(command=" ".join(sys.argv), seed=a.seed, index=a.index, steps=trace(a.seed, a.index))
        if a.out:
            a.out.write_text(json.dumps(res, indent=1))
        return
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, kw in (("worst_noise", {}), ("with_relay", dict(relay=True))):
            r = run(a.samples, a.seed, pathlib.Path(tmp) / name, **kw)
            s = json.loads((pathlib.Path(tmp) / name / "summary.json").read_text())
            r["adversarial_worst"] = {k: s["adversarial"]["worst"].get(k) for k in WORST}
            r["targets"] = s["adversarial"]["per_objective"]["worst_noise"].get("targets")
            res[name] = r
            print(name, json.dumps({k: r["tightness"][k] for k in KEYS}), json.dumps(r["adversarial_worst"]),
                  "realisations", r["realisations"], f"{r['wall_s']:.0f} s",
                  "held" if r["guarantee_held"] else "NOT HELD", flush=True)
    out = dict(command=" ".join(sys.argv), samples=a.samples, seed=a.seed, runs=res)
    if a.out:
        a.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
