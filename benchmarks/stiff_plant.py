"""Probe (session 14): per-sample peak errors of plant integrators against RK4 at 0.1 ms.

python benchmarks/stiff_plant.py N SEED "((name, plant_steps, integrator), ...)"; CFG="{...}" changes
the two-rate configuration (e.g. CFG="{'soil_contact': 'fade'}" for the fading force, or its
speed_eps, or the contact_length). Prints compile and run times and the per-sample differences to the first
variant (the reference); saves /tmp/s14/many2_N_sSEED.npz. Results: docs/results/integrators_stiff_s14.json.
"""
import sys, dataclasses, time, numpy as np, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from exjax import config as C, simulate as sim, montecarlo as mc
from exjax.config import Integrator
cfg = C.Config(**{**C.TWO_RATE, **eval(__import__('os').environ.get('CFG', '{}'))}).validate()
model = sim.build_model(cfg); spec = sim.spec_of(cfg)
seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
key = jax.random.key(seed)
n = int(sys.argv[1]) if len(sys.argv) > 1 else 256
variants = eval(sys.argv[3]) if len(sys.argv) > 3 else (("ref", 10, "rk4"), ("rk4", 1, "rk4"), ("rk4_h", 2, "rk4"), ("heun", 1, "heun"))
res = {}
B = 128
for name, ps, integ in variants:
    sp = dataclasses.replace(spec, plant_steps=ps, integrator=Integrator(integ))
    t = time.time()
    f = jax.jit(jax.vmap(lambda i: mc.reduce_rollout(sim.rollout(model, mc.sample_one(model, cfg, key, i), sp)))).lower(jnp.arange(B)).compile()
    tc = time.time() - t
    out = []
    t = time.time()
    for b in range(0, n, B):
        r = f(jnp.arange(b, b + B))
        out.append(np.concatenate([np.rad2deg(np.asarray(r["peak_e_sub"])), 100 * np.asarray(r["peak_tip_sub"])[:, None]], 1))
    res[name] = np.concatenate(out)
    print(name, "compile %.1fs" % tc, "run %.1fs" % (time.time() - t), "%.1f samples/s" % (n / (time.time() - t)), flush=True)
import os; os.makedirs("/tmp/s14", exist_ok=True); np.savez("/tmp/s14/many2_%d_s%d.npz" % (n, seed), **res)
ref = res["ref"]
for name in res:
    if name == "ref": continue
    d = res[name] - ref
    print(name, "max|d| deg/cm", np.round(np.abs(d).max(0), 3), "p99", np.round(np.percentile(np.abs(d), 99, 0), 3), "median", np.round(np.median(np.abs(d), 0), 4),
          "maxima", np.round(res[name].max(0), 3), "ref", np.round(ref.max(0), 3), flush=True)
