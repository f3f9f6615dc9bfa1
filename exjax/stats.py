"""Statistics that scale with N: exact binomial bounds on violation probabilities, and an
extreme-value estimate of each joint's error tail.

- ``violation_bound``: the Clopper-Pearson one-sided upper bound on the probability p of a
  violation kind from k violating samples of n (``scipy.stats.binomtest``), valid for
  k > 0 too. At k = 0 it equals the scenario epsilon 1 - beta^(1/n).
- ``gev_tail``: a GEV fit (``scipy.stats.genextreme``) of the per-sample maxima, the
  level exceeded with probability 1/T per sample (T = 10^6 by default), and a bootstrap
  interval of that level. SciPy's shape c is minus the usual xi: c > 0 is a bounded
  (Weibull-type) tail, c < 0 a heavy (Frechet-type) one. An estimate, never a guarantee:
  it extrapolates a fitted model beyond the data.
"""
from __future__ import annotations

import numpy as np
from scipy import stats


def violation_bound(k: int, n: int, beta: float = 1e-3) -> float:
    """Upper bound on P(violation) at confidence 1 - beta from k violations in n samples."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n > 0, got k = {k}, n = {n}")
    return float(stats.binomtest(int(k), int(n), alternative="less").proportion_ci(confidence_level=1 - beta).high)


def violation_bounds(counts: dict, n: int, betas=(1e-3, 1e-6)) -> dict:
    """{kind: {violating_samples, upper_bound_beta_...}} for each count of violating samples."""
    return {kind: dict(violating_samples=int(k), **{f"p_upper_beta_{b:g}": violation_bound(int(k), n, b)
                                                    for b in betas})
            for kind, k in counts.items()}


def gev_tail(maxima, period: float = 1e6, n_boot: int = 100, conf: float = 0.95, seed: int = 0) -> dict:
    """GEV fit of per-sample maxima and the 1-in-``period`` level with a bootstrap interval.

    Returns the SciPy parameters (c, loc, scale), xi = -c, the level, its percentile
    bootstrap interval at ``conf`` (resampling the maxima, each refit warm-started at the
    fit), and the largest observed value."""
    x = np.asarray(maxima, float)
    x = x[np.isfinite(x)]
    if x.size < 50:
        return dict(samples=int(x.size), note="fewer than 50 finite maxima: no fit")
    c, loc, scale = stats.genextreme.fit(x)
    q = 1.0 - 1.0 / period
    level = float(stats.genextreme.ppf(q, c, loc, scale))
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(n_boot):
        cb, lb, sb = stats.genextreme.fit(rng.choice(x, x.size), c, loc=loc, scale=scale)
        boot.append(stats.genextreme.ppf(q, cb, lb, sb))
    boot = np.asarray(boot, float)
    boot = boot[np.isfinite(boot)]
    lo, hi = (np.percentile(boot, [50 * (1 - conf), 50 * (1 + conf)]) if boot.size else (np.nan, np.nan))
    return dict(samples=int(x.size), c=float(c), xi=float(-c), loc=float(loc), scale=float(scale),
                period=period, level=level, level_ci=[float(lo), float(hi)], ci_conf=conf,
                bootstrap=int(boot.size), observed_max=float(x.max()),
                note=f"estimate from a fitted GEV, not a guarantee: the level exceeded once in {period:g} samples")


def qq_points(maxima, fit: dict):
    """(theoretical, empirical) quantiles of the finite maxima under the fitted GEV."""
    x = np.sort(np.asarray(maxima, float)[np.isfinite(maxima)])
    p = (np.arange(1, x.size + 1) - 0.5) / x.size
    return stats.genextreme.ppf(p, fit["c"], fit["loc"], fit["scale"]), x
