"""Probe (session 14): cost split of the two-rate loop: samples/s with the plant's RK4 (4 derivatives), Heun (2),
symplectic Euler (1), and RK4 x 2 per substep, alternating in one sitting, 128 samples."""
import time, dataclasses, numpy as np, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from exjax import config as C, simulate as sim, montecarlo as mc
from exjax.config import Integrator
cfg = C.Config(**C.TWO_RATE).validate()
model = sim.build_model(cfg); spec = sim.spec_of(cfg)
key = jax.random.key(0); idx = jnp.arange(128)
vs = {"rk4": (Integrator.RK4, 1), "heun": (Integrator.HEUN, 1), "euler": (Integrator.SYMPLECTIC_EULER, 1),
      "rk4x2": (Integrator.RK4, 2)}
fs = {}
for n, (ig, ps) in vs.items():
    sp = dataclasses.replace(spec, integrator=ig, plant_steps=ps)
    fs[n] = jax.jit(jax.vmap(lambda i, sp=sp: mc.reduce_rollout(
        sim.rollout(model, mc.sample_one(model, cfg, key, i), sp)))).lower(idx).compile()
res = {n: [] for n in vs}
for rep in range(3):
    for n in vs:
        t = time.time(); jax.block_until_ready(fs[n](idx)); res[n].append(128 / (time.time() - t))
for n in vs: print(n, "samples/s", [round(x, 1) for x in res[n]], "s/sample %.5f" % (1 / np.median(res[n])))
