"""Statistics that scale with N: exact binomial bounds on violation probabilities, and an
extreme-value estimate of each joint's error tail.

- ``violation_bound``: the Clopper-Pearson one-sided upper bound on the probability p of a
  violation kind from k violating samples of n (``scipy.stats.binomtest``), valid for
  k > 0 too. At k = 0 it equals the scenario epsilon 1 - beta^(1/n).
- ``gev_tail``: a GEV fit (``scipy.stats.genextreme``) of the per-sample maxima, the
  level exceeded with probability 1/T per sample (T = 10^6 by default), and a bootstrap
  interval of that level. Beyond 10^4 samples the fit takes block maxima (the largest of
  B consecutive samples, B = ceil(N / 10^4)), so its cost stays flat in N: one SciPy fit
  of 10^6 points takes 9-16 s here, and the bootstrap refits 100 times per joint. The
  maximum of B independent samples has the distribution F^B, so the per-sample level
  1 - 1/T is the block level (1 - 1/T)^B; the block maximum is also what the GEV
  describes in the first place (Fisher-Tippett), so larger blocks fit its tail better.
  SciPy's shape c is minus the usual xi: c > 0 is a bounded (Weibull-type) tail, c < 0 a
  heavy (Frechet-type) one. An estimate, never a guarantee:
  it extrapolates a fitted model beyond the data.
  The first fit is SciPy's ``genextreme.fit``; the bootstrap refits run SciPy's own
  optimiser (``optimize.fmin``, as ``fit`` does) on ``gev_nnlf``, SciPy's penalised
  likelihood of ``genextreme`` written once in plain NumPy: the same function, value for
  value (tested), without SciPy's generic wrappers, which dominated the refits (session 15:
  3.7 -> 0.9 s per joint at N = 400, 8.8 -> 3.5 s at N = 10^4, the same fits to the bit).
"""
from __future__ import annotations

import numpy as np
from scipy import optimize, stats

_LOGXMAX = float(np.log(np.finfo(float).max))
_TINY = float(np.finfo(float).tiny)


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


def block_maxima(x, block: int):
    """The largest of each ``block`` consecutive values (a remainder short of a block is left out)."""
    x = np.asarray(x, float)
    m = x.size // block
    return x[:m * block].reshape(m, block).max(axis=1)


def gev_nnlf(theta, x) -> float:
    """SciPy's penalised negative log-likelihood of ``genextreme`` at theta = (c, loc, scale)
    (``genextreme._penalized_nnlf``): -sum log pdf over the data inside the support, plus
    100 log(float max) per point outside it or of non-finite density, plus N log(scale);
    inf where scale <= 0 or c is not finite. The same operations in the same order, so the
    same values (``tests/test_stats.py``)."""
    c, loc, scale = (float(v) for v in theta)
    if not (np.isfinite(c) and scale > 0):
        return np.inf
    z = (x - loc) / scale
    lo = 1.0 / min(c, -_TINY) if c < 0 else -np.inf
    hi = 1.0 / max(c, _TINY) if c > 0 else np.inf
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        inside = (lo <= z) & (z <= hi)
        z = z[inside]
        if c != 0:
            cz = c * z
            lex = np.log1p(-cz)
            ll = lex / c  # SciPy's log1p(-c z) / c, the same value
        else:
            cz, lex, ll = np.zeros_like(z), np.zeros_like(z), -z  # the Gumbel limit
        logpdf = np.where(~((cz == 1) | (cz == -np.inf)), -np.exp(ll) + ll - lex, -np.inf)
        if c == 1:
            logpdf[z == 1] = 0.0
    fin = np.isfinite(logpdf)
    n_bad = int(np.count_nonzero(~inside)) + int(fin.size - np.count_nonzero(fin))
    return -np.sum(logpdf[fin]) + n_bad * _LOGXMAX * 100 + x.size * np.log(scale)


def gev_refit(x, start):
    """``genextreme.fit(x, c, loc=loc, scale=scale)`` from start = (c, loc, scale): SciPy's
    optimiser on ``gev_nnlf``, as ``fit`` runs it (``optimize.fmin``, its defaults)."""
    x = np.ravel(np.asarray(x, float))
    vals = optimize.fmin(gev_nnlf, np.asarray(start, float), args=(x,), disp=0)
    if not (np.isfinite(vals[0]) and vals[2] > 0):
        raise stats.FitError("Optimization converged to parameters that are outside the range allowed by the "
                             "distribution.")
    return tuple(float(v) for v in vals)


def gev_tail(maxima, period: float = 1e6, n_boot: int = 100, conf: float = 0.95, seed: int = 0,
             max_fit: int = 10_000, keep_boot: bool = False) -> dict:
    """GEV fit of per-sample maxima and the 1-in-``period`` level with a bootstrap interval.

    Returns the SciPy parameters (c, loc, scale) of the fitted block maximum, xi = -c, the
    block size (1 up to ``max_fit`` finite maxima), the per-sample level, its percentile
    bootstrap interval at ``conf`` (resampling the fitted maxima, each refit warm-started
    at the fit), and the largest observed value; with ``keep_boot`` the bootstrap's
    (c, loc, scale) too."""
    x = np.asarray(maxima, float)
    x = x[np.isfinite(x)]
    if x.size < 50:
        return dict(samples=int(x.size), note="fewer than 50 finite maxima: no fit")
    block = max(1, -(-x.size // max_fit))
    observed, n_finite = float(x.max()), int(x.size)
    x = block_maxima(x, block)
    c, loc, scale = stats.genextreme.fit(x)
    rng = np.random.default_rng(seed)
    params = [list(gev_refit(rng.choice(x, x.size), (c, loc, scale))) for _ in range(n_boot)]
    fit = dict(samples=n_finite, block=int(block), fitted_maxima=int(x.size), c=float(c), xi=float(-c),
               loc=float(loc), scale=float(scale), boot_params=params)
    fit.update(level_at(fit, period, conf), observed_max=observed,
               note=f"estimate from a fitted GEV, not a guarantee: the level exceeded once in {period:g} samples")
    if not keep_boot:
        fit.pop("boot_params")
    return fit


def level_at(fit: dict, period: float, conf: float = 0.95) -> dict:
    """The 1-in-``period`` per-sample level of a ``gev_tail(..., keep_boot=True)`` fit and
    its percentile interval over the fit's bootstrap refits (another period, no refit)."""
    q = (1.0 - 1.0 / period) ** fit["block"]  # the block maximum's quantile of the per-sample level
    level = float(stats.genextreme.ppf(q, fit["c"], fit["loc"], fit["scale"]))
    boot = np.asarray([stats.genextreme.ppf(q, *p) for p in fit["boot_params"]], float)
    boot = boot[np.isfinite(boot)]
    lo, hi = (np.percentile(boot, [50 * (1 - conf), 50 * (1 + conf)]) if boot.size else (np.nan, np.nan))
    return dict(period=period, level=level, level_ci=[float(lo), float(hi)], ci_conf=conf, bootstrap=int(boot.size))


def qq_points(maxima, fit: dict):
    """(theoretical, empirical) quantiles of the fitted (block) maxima under the fitted GEV."""
    x = np.asarray(maxima, float)
    x = np.sort(block_maxima(x[np.isfinite(x)], fit.get("block", 1)))
    p = (np.arange(1, x.size + 1) - 0.5) / x.size
    return stats.genextreme.ppf(p, fit["c"], fit["loc"], fit["scale"]), x
