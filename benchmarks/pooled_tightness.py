"""The tightness ratios of two configurations over the same realisations (session 37, A71).

    python -m benchmarks.pooled_tightness --runs DIR_A DIR_B --configs A.toml B.toml
        --realisations FILE.npz [FILE.npz ...] [--out FILE.json]

A ratio is a bound over the worst found, and a run's adversarial search aims at its own
configuration's bounds, so two runs' ratios differ by their searches as well as by their bounds.
This evaluates the searched and constructed realisations FILE (a run's
``adversarial_realisations.npz``; several are concatenated) under each configuration and pools them with that
configuration's random samples (DIR_A, DIR_B: ``studies.worst_case`` runs of the same seed and
sample count, one per configuration), then prints ``studies.summary.tightness`` of each: both
configurations over the same random and the same adversarial inputs.
"""
from __future__ import annotations

import argparse
import glob
import json
import pathlib
import sys

from studies._cli import setup_host_devices

setup_host_devices()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

KEYS = ("eta_halfwidth_ratio_sets", "edot_halfwidth_ratio", "eta_halfwidth_ratio", "apriori_ratio")


def evaluate(model, spec, real, batch=128):
    """Per-sample reductions (``montecarlo.reduce_rollout``) of the realisations dict ``real``."""
    from exjax import simulate as sim
    from exjax.montecarlo import reduce_rollout

    f = jax.jit(jax.vmap(lambda s: reduce_rollout(sim.rollout(model, s, spec))))
    n, parts = real["kc"].shape[0], []
    for a in range(0, n, batch):
        idx = np.arange(a, min(a + batch, n))
        pad = np.concatenate([idx, np.full(batch - len(idx), idx[-1])])  # one program for every batch
        red = f(sim.Sample(**{k: jnp.asarray(v[pad]) for k, v in real.items()}))
        parts.append({k: np.asarray(v)[: len(idx)] for k, v in red.items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def random_part(run: pathlib.Path):
    """(arrays, step maxima) of a run's random samples, from its saved samples and chunks."""
    from exjax.montecarlo import STEP_KEYS

    arrays = {k: np.load(run / "samples" / f"{k}.npy") for k in ("finite", "peak_e_sub")}
    chunks = [np.load(f) for f in sorted(glob.glob(str(run / "chunks" / "*.npz")))]
    step = {k: np.max(np.concatenate([c["stepmax_" + k].reshape(-1, *c["stepmax_" + k].shape[-2:])
                                      for c in chunks]), axis=0) for k in STEP_KEYS}
    return arrays, step


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", nargs=2, type=pathlib.Path, required=True)
    p.add_argument("--configs", nargs=2, type=pathlib.Path, required=True)
    p.add_argument("--realisations", type=pathlib.Path, nargs="+", required=True)
    p.add_argument("--out", type=pathlib.Path)
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as the studies run
    from exjax import simulate as sim
    from exjax.montecarlo import step_maxima
    from studies.summary import tightness
    from studies._cli import load_config

    files = [dict(np.load(f)) for f in args.realisations]
    real = {k: np.concatenate([f[k] for f in files]) for k in files[0]}
    out = {"realisations": [str(f) for f in args.realisations], "count": int(real["kc"].shape[0])}
    for run, path in zip(args.runs, args.configs):
        cfg = load_config(path)
        model, spec = sim.build_model(cfg), sim.spec_of(cfg)
        red = evaluate(model, spec, real)
        arrays, step = random_part(run)
        t = tightness([arrays, red], model, "random and adversarial", stepmax=[step, step_maxima(red)])
        viol = {k: int(np.sum(v)) for k, v in red.items() if k.endswith("violations") and np.sum(v)}
        out[str(path)] = dict(run=str(run), violations=viol, finite=int(red["finite"].sum()),
                              **{k: t[k] for k in KEYS if k in t})
        print(path, json.dumps(out[str(path)]), flush=True)
    if args.out:
        args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    sys.exit(main())
