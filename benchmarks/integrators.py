"""The plant's integrator against a fine-step float64 reference, on the default summary's
figures (issue 12: speed, with the figures unchanged within a stated tolerance). Not a test.

    python -m benchmarks.integrators [--samples 500] [--reference rk4x10]
        [--variants rk4x1 heunx1 midpointx1 symplectic_eulerx1] [--set KEY=VALUE ...] [--out FILE.json]

A variant is INTEGRATOR x STEPS: STEPS integrator steps per 1 ms substep under the held
torque (rk4x10: RK4 at 0.1 ms). Each runs the same samples (seed 0 of the default
two-rate configuration) through the real batch runner, on every host device. Printed
and saved per variant: the batch's compile and run time, samples/s, the summary figures
(max and p99 of the per-sample worst |e| at 1 ms per joint, the worst tip error, the
peak torques, the soundness counts, the largest premise and tube ratios) and, per
sample, the largest deviation from the reference of the worst |e| and tip error.
``--set`` changes the configuration of every variant (a TOML value: ``--set soil_contact='"fade"'``,
``--set contact_length=0.02``; session 14's A58 measurements).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import two_rate_config  # noqa: E402

COUNTS = ("containment_violations_premise", "cost_violations_premise", "eta_violations", "mismatch_violations",
          "depth_violations", "payload_cap_violations", "da_violations")


def figures(red):
    """The summary's figures of one variant's per-sample reductions."""
    e = np.rad2deg(red["peak_e_sub"])
    return dict(
        failed=int(np.sum(~red["finite"].astype(bool))),
        max_e_deg=e.max(0).tolist(), p99_e_deg=np.percentile(e, 99, axis=0).tolist(),
        max_tip_cm=float(100 * red["peak_tip_sub"].max()),
        peak_tau_kNm=(red["peak_tau"].max(0) / 1e3).tolist(),
        max_premise_ratio=float(red["max_premise_ratio"].max()),
        max_tube_ratio=float(red["max_tube_ratio"].max()),
        max_eta_ratio=red["max_eta_ratio"].max(0).tolist(),
        counts={k: int(red[k].sum()) for k in COUNTS})


def run(variant: str, n: int, chunk: int, changes=None):
    integ, steps = variant.split("x")
    cfg = dataclasses.replace(two_rate_config(**(changes or {})), integrator=integ, plant_steps=int(steps))
    model, spec = sim.build_model(cfg), sim.spec_of(cfg)
    t0 = time.perf_counter()
    runner = mc.BatchRunner(model, cfg, spec, jax.random.key(0), chunk)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    parts = [runner(s0, min(s0 + runner.padded, n)) for s0 in range(0, n, runner.padded)]
    run_s = time.perf_counter() - t0
    red = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return red, dict(variant=variant, devices=len(jax.devices()), samples=n, chunk=chunk,
                     compile_s=round(compile_s, 2), run_s=round(run_s, 2), samples_per_s=round(n / run_s, 1))


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks.integrators", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--reference", default="rk4x10")
    ap.add_argument("--variants", nargs="+", default=["rk4x1", "heunx1", "midpointx1", "symplectic_eulerx1"])
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="configuration changes (TOML values)")
    ap.add_argument("--out", default=None, help="also write the results to this JSON file")
    args = ap.parse_args()
    import tomllib
    changes = tomllib.loads("\n".join(args.set))
    ref, info = run(args.reference, args.samples, args.chunk, changes)
    rows = [dict(info, figures=figures(ref))]
    print(json.dumps(rows[-1]), flush=True)
    e_ref = np.rad2deg(ref["peak_e_sub"])
    for v in args.variants:
        red, info = run(v, args.samples, args.chunk, changes)
        e = np.rad2deg(red["peak_e_sub"])
        dev = dict(max_abs_dev_e_deg=np.nanmax(np.abs(e - e_ref), axis=0).tolist(),
                   p99_abs_dev_e_deg=np.nanpercentile(np.abs(e - e_ref), 99, axis=0).tolist(),
                   median_abs_dev_e_deg=np.nanmedian(np.abs(e - e_ref), axis=0).tolist(),
                   max_abs_dev_tip_cm=float(100 * np.nanmax(np.abs(red["peak_tip_sub"] - ref["peak_tip_sub"]))))
        rows.append(dict(info, figures=figures(red), per_sample_deviation=dev))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(reference=args.reference, changes=changes, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
