"""Probe (session 33): does the constructed worst-case noise find larger |eta| when it is also aimed
against the sign eta had at its target? A sizing probe of the adversary (issue 11: the ratios are
over the worst found, random and adversarial).

    python -m benchmarks.eta_sign_probe [--samples 1000] [--seed 181] [--out FILE.json]

``exjax.search.worst_noise_from`` aims, for every control step k and joint j, the noise pattern at
the largest |eta_j| of period k on the sample worst there, with the sign eta had at that substep.
eta is the mismatch m = a - qdd plus the inner observer's part, and the observer part's response
to m (the observer lags it) adds to m with its own sign; so the sign of the base sample's eta (its
random noise's part and m's) need not be the sign in which the pattern and the m-driven parts add
up. ``eta_both_signs=True`` adds the opposite sign at every target (twice the eta realisations).
This probe runs ``studies.worst_case`` with the constructed noise alone, once as the code does it
and once with both signs, on the same random samples, and prints the tightness of each.
"""
from __future__ import annotations

import argparse
import functools
import json
import pathlib
import sys
import tempfile
import time

from studies._cli import setup_host_devices

setup_host_devices()

from exjax import search  # noqa: E402
from studies import worst_case  # noqa: E402

KEYS = ("eta_halfwidth_ratio_sets", "eta_halfwidth_ratio", "edot_halfwidth_ratio", "apriori_ratio")


def run(samples, seed, out, **kw):
    """studies.worst_case with the constructed noise alone, ``search.worst_noise_from`` given ``kw``
    (benchmarks.relay_probe runs it too): its tightness, verdict and worst found."""
    orig = search.worst_noise_from
    if kw:
        search.worst_noise_from = functools.partial(orig, **kw)
    try:
        t0 = time.perf_counter()
        rc = worst_case.main(["--samples", str(samples), "--seed", str(seed), "--adversarial", "1",
                              "--adversarial-objective", "worst_noise", "--integration-check", "0",
                              "--out", str(out), "--force"])
        wall = time.perf_counter() - t0
    finally:
        search.worst_noise_from = orig
    if rc != 0:
        sys.exit(f"worst_case returned {rc}")
    s = json.loads((out / "summary.json").read_text())
    adv = s.get("adversarial", {})
    return dict(tightness={k: s["tightness"].get(k) for k in KEYS}, guarantee_held=s["guarantee_held"],
                verdict=s["verdict"], realisations=adv.get("k"), wall_s=wall,
                worst_found_deg=s["tightness"].get("worst_found_deg"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=181)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    a = ap.parse_args()
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, kw in (("own_sign", {}), ("both_signs", dict(eta_both_signs=True))):
            res[name] = run(a.samples, a.seed, pathlib.Path(tmp) / name, **kw)
            print(name, json.dumps(res[name]["tightness"]), "realisations", res[name]["realisations"],
                  f"{res[name]['wall_s']:.0f} s", "held" if res[name]["guarantee_held"] else "NOT HELD", flush=True)
    out = dict(command=" ".join(sys.argv), samples=a.samples, seed=a.seed, runs=res)
    if a.out:
        a.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
