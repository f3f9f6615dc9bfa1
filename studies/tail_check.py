"""Does a tail fit from few samples predict what many show? A GEV fit of a run's first n
samples against the maximum of all N.

    python -m studies.tail_check RUN_DIR [--fit-samples 10000] [--out FILE.json]

RUN_DIR is a ``studies.worst_case`` output of N samples. Every sample depends only on the
seed and its index, so samples 0..n-1 are what a run of n samples on that seed reports.
Per joint, on the per-sample peak |e| at 1 ms (exjax.stats.gev_tail):
- the fit of the first n: its 1-in-N level with its 95 % bootstrap interval, beside the
  observed maximum of all N (the level the maximum of N samples reaches with probability
  1 - 1/e = 0.63), and how many of the N exceed that level (about 1 if the fit is right);
- the maximum of N is itself random, so the check that can fail is its calibration: under
  the fit, and given the n fitted samples, P(max of N <= observed) = F(observed)^(N - n),
  averaged over the bootstrap's fits (near 0: the fit overestimates the tail, near 1: it
  underestimates it; uniform if the fit is right), and the 95 % predictive interval of
  that maximum under the same fits;
- the 1-in-10^6 level from the first n and from all N.
"""
from __future__ import annotations

import json
import pathlib

from studies._cli import JOINTS, CliError, Parser, check_writable, positive_int, run_cli


def compare(peaks_deg, n_fit: int, n_boot: int = 100) -> dict:
    """{joint: figures} for per-sample peaks (N, 3) in deg (NaN: failed, left out), fitting
    the finite ones among the first ``n_fit``."""
    import numpy as np
    from scipy import stats

    from exjax import stats as xs

    out = {}
    for i, j in enumerate(JOINTS):
        x_all = np.asarray(peaks_deg[:, i], float)
        first, x = x_all[:n_fit], x_all[np.isfinite(x_all)]
        first = first[np.isfinite(first)]
        n, n_first = x.size, first.size  # finite samples, all and in the fitted part
        small = xs.gev_tail(first, period=n, n_boot=n_boot, keep_boot=True)
        if "level" not in small:
            raise CliError(f"{j}: {small['note']}")
        small_1e6 = xs.level_at(small, 1e6)  # the same fit and refits, another period
        full_1e6 = xs.gev_tail(x, period=1e6, n_boot=n_boot)
        obs, obs_first = float(x.max()), float(first.max())
        lo, hi = small["level_ci"]
        # The maximum of N contains the n fitted samples: given them, P(max of N <= y) =
        # F(y)^(N - n) for y >= their maximum. The fit's parameters as the bootstrap spreads
        # them: the point fit alone would be overconfident, for this extrapolates N / n times.
        rest = (n - n_first) / small["block"]  # blocks of the fit in the samples not fitted
        rng = np.random.default_rng(0)
        pit, draws = [], []
        for cb, lb, sb in small["boot_params"]:
            g = stats.genextreme(cb, lb, sb)
            pit.append(np.exp(rest * g.logcdf(obs)))
            draws.append(np.maximum(obs_first, g.ppf(rng.uniform(size=50) ** (1 / rest))))
        pit = float(np.nanmean(pit))
        pred = [float(v) for v in np.nanpercentile(np.concatenate(draws), [2.5, 97.5])]
        out[j] = dict(
            fit_samples=n_first, samples=n, xi_fit=small["xi"], xi_all=full_1e6["xi"],
            fit_level_1_in_N=small["level"], fit_ci_1_in_N=small["level_ci"], observed_max_N=obs,
            observed_max_fitted=obs_first, observed_in_ci=bool(lo <= obs <= hi),
            observed_side="inside" if lo <= obs <= hi else ("below" if obs < lo else "above"),
            exceed_fit_level_1_in_N=int(np.sum(x > small["level"])), fit_p_max_below_observed=pit,
            fit_max_N_95=pred,
            fit_level_1_in_1e6=small_1e6["level"], fit_ci_1_in_1e6=small_1e6["level_ci"],
            all_level_1_in_1e6=full_1e6["level"], all_ci_1_in_1e6=full_1e6["level_ci"],
            all_block=full_1e6["block"])
    return out


def main(argv=None):
    ap = Parser(prog="python -m studies.tail_check", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=pathlib.Path, help="a studies.worst_case output folder")
    ap.add_argument("--fit-samples", type=positive_int, default=10000, help="the first n samples are fitted")
    ap.add_argument("--bootstrap", type=positive_int, default=100, help="bootstrap refits per interval")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="write the comparison as JSON here")
    args = ap.parse_args(argv)
    import numpy as np

    from studies import _store

    if not _store.has_samples(args.run_dir):
        raise CliError(f"{args.run_dir} holds no samples/ (or samples.npz): not a worst_case output folder")
    check_writable(args.out)  # before minutes of fitting, not after
    a = _store.load_samples(args.run_dir)
    missing = {"finite", "peak_e_sub"} - set(a)
    if missing:
        raise CliError(f"{args.run_dir}: no {', '.join(sorted(missing))} per sample (a run before the 1 ms peaks)")
    n = int(a["finite"].shape[0])
    if args.fit_samples * 10 > n:
        raise CliError(f"--fit-samples {args.fit_samples} against {n} samples: fit at most a tenth of the run")
    ok = np.asarray(a["finite"], bool)
    peaks = np.where(ok[:, None], np.rad2deg(np.asarray(a["peak_e_sub"])), np.nan)  # failed: left out, counted
    res = dict(run_dir=str(args.run_dir), samples=n, failed_samples=int((~ok).sum()),
               joints=compare(peaks, args.fit_samples, args.bootstrap),
               meaning="a GEV fit is an estimate, never a guarantee; observed_in_ci says whether the observed "
                       "maximum of N lies in the fit's bootstrap interval for the 1-in-N level")
    print(f"fit of the first {args.fit_samples} of {n} samples, peak |e| at 1 ms [deg]")
    print(f"{'joint':7s} {'1-in-N level (95 %)':>22s} {'max of N':>9s} {'N > level':>9s} {'P(max<=obs)':>11s} "
          f"{'max of N, 95 % predicted':>25s} {'1e6 from n':>10s} {'1e6 from N':>10s}")
    for j, r in res["joints"].items():
        lo, hi = r["fit_ci_1_in_N"]
        plo, phi = r["fit_max_N_95"]
        print(f"{j:7s} {r['fit_level_1_in_N']:7.3f} ({lo:.3f}-{hi:.3f}) {r['observed_max_N']:9.3f} "
              f"{r['exceed_fit_level_1_in_N']:9d} {r['fit_p_max_below_observed']:11.3g} {plo:12.3f}-{phi:.3f}"
              f"{r['fit_level_1_in_1e6']:11.3f} {r['all_level_1_in_1e6']:10.3f}")
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
