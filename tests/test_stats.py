"""Tail statistics against closed forms and a known distribution (exjax.stats)."""
import numpy as np
import pytest
from scipy import stats as ss

from exjax import stats as xs


@pytest.mark.parametrize("n", [10, 1000, 100000])
def test_clopper_pearson_with_no_violation_is_the_scenario_epsilon(n):
    for beta in (1e-3, 1e-6):
        assert xs.violation_bound(0, n, beta) == pytest.approx(1 - beta ** (1 / n), rel=1e-9)


@pytest.mark.parametrize("k,n", [(1, 100), (7, 1000), (50, 50)])
def test_clopper_pearson_with_violations_is_the_beta_quantile(k, n):
    """Upper bound = the (1 - beta) quantile of Beta(k + 1, n - k) (1 where k = n)."""
    beta = 1e-3
    ref = 1.0 if k == n else ss.beta.ppf(1 - beta, k + 1, n - k)
    assert xs.violation_bound(k, n, beta) == pytest.approx(ref, rel=1e-7)
    assert xs.violation_bound(k, n, beta) >= k / n


def test_bad_counts_are_refused():
    for k, n in ((-1, 10), (11, 10), (0, 0)):
        with pytest.raises(ValueError):
            xs.violation_bound(k, n)


def test_gev_fit_recovers_a_known_tail():
    """Maxima drawn from a GEV with a bounded tail (SciPy c = 0.2, xi = -0.2): the fit finds
    the shape, and its interval for the 1-in-10^4 level holds the true level."""
    c, loc, scale = 0.2, 5.0, 1.0
    x = ss.genextreme.rvs(c, loc=loc, scale=scale, size=5000, random_state=1)
    fit = xs.gev_tail(x, period=1e4, n_boot=40, seed=2)
    assert fit["xi"] == pytest.approx(-c, abs=0.05)
    true_level = ss.genextreme.ppf(1 - 1e-4, c, loc, scale)
    assert fit["level_ci"][0] <= true_level <= fit["level_ci"][1]
    assert fit["level"] == pytest.approx(true_level, rel=0.05)
    th, em = xs.qq_points(x, fit)
    assert np.corrcoef(th, em)[0, 1] > 0.999


def test_too_few_maxima_give_no_fit():
    assert "level" not in xs.gev_tail(np.arange(10.0))


def test_gev_fit_on_block_maxima_keeps_the_per_sample_level():
    """Above max_fit samples the fit takes block maxima; the GEV is max-stable, so the
    per-sample 1-in-10^4 level it reports is still the drawn distribution's."""
    c, loc, scale = 0.2, 5.0, 1.0
    x = ss.genextreme.rvs(c, loc=loc, scale=scale, size=20000, random_state=3)
    fit = xs.gev_tail(x, period=1e4, n_boot=30, seed=4, max_fit=2000)
    assert fit["block"] == 10 and fit["fitted_maxima"] == 2000 and fit["samples"] == 20000
    assert fit["observed_max"] == x.max()
    true_level = ss.genextreme.ppf(1 - 1e-4, c, loc, scale)
    assert fit["level_ci"][0] <= true_level <= fit["level_ci"][1]
    assert fit["level"] == pytest.approx(true_level, rel=0.03)  # the block's level is 6 % higher
    th, em = xs.qq_points(x, fit)
    assert th.size == 2000 and np.corrcoef(th, em)[0, 1] > 0.999


def test_tail_check_finds_a_right_fit_calibrated_and_a_wrong_one_not(tmp_path):
    """studies.tail_check on peaks drawn from one GEV: the fit of the first tenth puts the
    maximum of all within its predictive range; where the later samples are 30 % larger
    (a heavier tail than the fitted ones show) it says the fit underestimates."""
    import json

    from studies import tail_check
    from studies._cli import run_cli

    x = ss.genextreme.rvs(0.1, loc=2.0, scale=0.5, size=(20000, 3), random_state=5)
    np.savez(tmp_path / "samples.npz", peak_e_sub=np.deg2rad(x), finite=np.ones(20000, bool))
    assert run_cli(tail_check.main, [str(tmp_path), "--fit-samples", "2000", "--bootstrap", "20",
                                     "--out", str(tmp_path / "t.json")]) == 0
    r = json.loads((tmp_path / "t.json").read_text())["joints"]
    # P(max of N <= observed) under the fit is uniform on (0, 1) if the fit is right
    assert all(0.002 < v["fit_p_max_below_observed"] < 0.998 for v in r.values())
    assert sum(v["fit_max_N_95"][0] <= v["observed_max_N"] <= v["fit_max_N_95"][1] for v in r.values()) >= 2
    y = x.copy()
    y[2000:] *= 1.3
    np.savez(tmp_path / "samples.npz", peak_e_sub=np.deg2rad(y), finite=np.ones(20000, bool))
    assert run_cli(tail_check.main, [str(tmp_path), "--fit-samples", "2000", "--bootstrap", "20",
                                     "--out", str(tmp_path / "t.json")]) == 0
    r = json.loads((tmp_path / "t.json").read_text())["joints"]
    assert all(v["fit_p_max_below_observed"] > 0.998 and v["observed_side"] == "above" for v in r.values()), r
    assert run_cli(tail_check.main, [str(tmp_path), "--fit-samples", "5000"]) == 2  # more than a tenth


def test_gev_likelihood_and_refit_are_scipys():
    """exjax.stats.gev_nnlf is SciPy's penalised genextreme likelihood value for value (inside
    the support: the public ``nnlf``; points outside it: the penalty ``fit`` minimises), and
    gev_refit is ``genextreme.fit`` from a start, to round-off."""
    rng = np.random.default_rng(3)
    for trial in range(200):
        x = ss.genextreme.rvs(rng.uniform(-0.5, 0.8), loc=rng.uniform(-1, 3), scale=rng.uniform(0.1, 2),
                              size=int(rng.integers(50, 2000)), random_state=rng)
        th = (rng.uniform(-1.0, 1.2) if trial % 7 else 0.0, rng.uniform(-1, 3), rng.uniform(0.05, 2))
        ref = ss.genextreme._penalized_nnlf(th, x)
        assert xs.gev_nnlf(th, x) == pytest.approx(ref, rel=1e-13), th
        inside = ss.genextreme.nnlf(th, x)
        if np.isfinite(inside):
            assert xs.gev_nnlf(th, x) == pytest.approx(inside, rel=1e-13)
    assert xs.gev_nnlf((0.1, 0.0, -1.0), x) == np.inf and xs.gev_nnlf((np.nan, 0.0, 1.0), x) == np.inf
    x = ss.genextreme.rvs(0.15, loc=2.0, scale=0.5, size=3000, random_state=8)
    start = ss.genextreme.fit(x)
    for k in range(5):
        b = rng.choice(x, x.size)
        np.testing.assert_allclose(xs.gev_refit(b, start), ss.genextreme.fit(b, start[0], loc=start[1], scale=start[2]),
                                   rtol=1e-9)
