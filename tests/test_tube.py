"""The a-priori tube (exjax.tube): its recursion is the loop's, its l1 bound is attained,
and every sample stays inside it."""
import dataclasses

import numpy as np
import pytest
from conftest import make_batch

from exjax import observer as obs_mod
from exjax import simulate as sim
from exjax import tube
from exjax.config import two_rate_config


@pytest.fixture(scope="module")
def two_rate_diag():
    cfg = two_rate_config(mode="bucket")
    model = sim.build_model(cfg)
    return cfg, model, dataclasses.replace(sim.spec_of(cfg), diagnostics=True)


def test_recursion_is_the_loops_and_tube_holds(two_rate_diag, batched_rollout):
    """The recursion's two halves, (e, e_dot) and the observer's error, both driven by the
    same unknown u_i = (int (dt - s) m ds, int m ds): solving the first for u_i from the
    loop's recorded states and feeding it to the second must reproduce the observer's
    recorded error at the next substep. This fails for a wrong sign, matrix or index."""
    cfg, model, spec = two_rate_diag
    batch = make_batch(model, 2, seed=7, spec=spec)
    out = sim.as_arrays(batched_rollout(model, batch, spec))
    dt = cfg.ts / cfg.n_sub
    f, g = np.array([[1.0, dt], [0.0, 1.0]]), np.array([dt**2 / 2, dt])
    a_o, k_o, b_n = obs_mod.matrices(cfg.observer_alpha, cfg.observer_beta, dt)
    q, qd, qdd = (np.asarray(a) for a in (model.ref.q, model.ref.qd, model.ref.qdd))
    for s in range(2):
        x = np.stack([out["e_sub"][s], out["edot_sub"][s]], -2).reshape(-1, 2, 3)  # (S, 2, 3)
        eps = out["eps_sub"][s].reshape(-1, 2, 3)
        noise = np.asarray(batch.noise[s]).reshape(-1, 3)
        da = np.repeat(out["delta_a"][s], cfg.n_sub, axis=0)
        worst = 0.0
        for j in range(3):
            k = np.array([cfg.kp[j], cfg.kv[j]])
            for i in range(0, x.shape[0] - 1, 7):
                d = np.array([q[i + 1, j] - q[i, j] - dt * qd[i, j] - dt**2 / 2 * qdd[i, j],
                              qd[i + 1, j] - qd[i, j] - dt * qdd[i, j]])
                u = (x[i + 1, :, j] - (f - np.outer(g, k)) @ x[i, :, j] - np.outer(g, k) @ eps[i, :, j]
                     + g * da[i, j] - d)
                pred = a_o @ eps[i, :, j] + k_o @ u + b_n * noise[i + 1, j]
                worst = max(worst, np.max(np.abs(pred - eps[i + 1, :, j]) / (np.abs(eps[i + 1, :, j]) + 1e-6)))
        assert worst < 1e-6, worst
    # every state inside the a-priori tube, at every substep, and delta_a inside its bound
    te, tv = np.asarray(model.bounds.tube_e), np.asarray(model.bounds.tube_edot)
    s_len = out["e_sub"].shape[1] * cfg.n_sub
    assert np.all(np.abs(out["e_sub"].reshape(2, -1, 3)) <= te[:s_len])
    assert np.all(np.abs(out["edot_sub"].reshape(2, -1, 3)) <= tv[:s_len])
    assert out["da_in"].all() and np.all(out["tube_ratio"] <= 1)


def test_delta_a_is_held_inside_the_bound_the_tube_rests_on(two_rate_diag, batched_rollout):
    """The controller clips delta_a at the tube's bound (so the tube needs no premise on it),
    and the guaranteed cost stays an upper bound at the clipped value: with the bound made
    small enough to bite, |delta_a| reaches it and never passes it, and no cost is above
    its bound."""
    from exjax.params import replace

    cfg, model, spec = two_rate_diag
    batch = make_batch(model, 1, seed=3, spec=spec)
    free = sim.as_arrays(batched_rollout(model, batch, spec))
    cap = 0.3 * float(np.abs(free["delta_a"]).max())
    tight = replace(model, bounds=replace(model.bounds, da_bound=np.full_like(np.asarray(model.bounds.da_bound), cap)))
    out = sim.as_arrays(batched_rollout(tight, batch, spec))
    da = np.abs(out["delta_a"])
    assert da.max() <= cap * (1 + 1e-12) and np.isclose(da.max(), cap, rtol=1e-6)  # the bisection: 2^-24
    assert out["da_in"].all() and np.all(out["cost"] <= out["cost_bound"] * (1 + 1e-9) + 1e-15)
    assert out["contained"].all()


def test_l1_bound_attained_by_sign_matched_mismatch():
    """The tube's mismatch term at an instant is the l1 sum of its taps; a mismatch constant
    within each substep with the sign of the tap reaches it (to the two components' sign
    agreement), run through the recursion itself, not through the taps."""
    dt, kp, kv = 1e-3, 900.0, 60.0
    t, b_u, _, _ = tube.loop_matrices(kp, kv, 0.05, 0.002, dt)
    taps = tube.loop_taps(np.full(3, kp), np.full(3, kv), 0.05, 0.002, dt, 3000, np.zeros(3),
                          np.zeros((3000, 3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    bound = taps.g_u[0][:, 0].sum()  # per unit |m|, e at steady state
    rows = np.stack([np.linalg.matrix_power(t, l)[0] for l in range(taps.g_u[0].shape[0])])
    sign = np.sign(rows @ b_u @ np.array([dt**2 / 2, dt]))
    m = sign[::-1][:3000] if len(sign) >= 3000 else np.concatenate([np.zeros(3000 - len(sign)), sign[::-1]])
    x = np.zeros(4)
    for i in range(3000):
        x = t @ x + b_u @ (np.array([dt**2 / 2, dt]) * m[i])
    assert 0.95 * bound <= abs(x[0]) <= bound * (1 + 1e-9), (abs(x[0]), bound)


def test_tube_floor_is_the_reach_of_the_envelope_class(capsys):
    """studies.cost_floor.tube_floor against independent references: scipy's quad of
    |[expm(A s) B]_e| for a constant half-width switched on at t = 0.2 s (an underdamped
    joint, where |g| differs from g), expm itself for the initial box; and the study's bad
    input is a one-line error (status 2) before any compute."""
    import scipy.integrate
    import scipy.linalg

    from studies._cli import run_cli
    from studies import cost_floor

    kp, kv, dt, n = np.array([900.0, 400.0, 100.0]), np.array([60.0, 8.0, 3.0]), 1e-3, 600
    h = np.array([3.0, 10.0, 50.0])
    half = np.zeros((n, 3))
    half[200:] = h
    got = cost_floor.tube_floor(kp, kv, dt, half, 0.0, 0.0)
    got_init = cost_floor.tube_floor(kp, kv, dt, np.zeros((n, 3)), 0.01, 0.02)
    for j in range(3):
        a = np.array([[0.0, 1.0], [-kp[j], -kv[j]]])
        for i in (250, 400, 600):  # e at t = i dt from the input over [0.2 s, t]
            ref = h[j] * scipy.integrate.quad(lambda s: abs(scipy.linalg.expm(a * s)[0, 1]), 0.0, (i - 200) * dt,
                                              limit=400)[0]
            np.testing.assert_allclose(got[i, j], ref, rtol=2e-3)
        assert np.all(got[:201, j] == 0)
        phi = scipy.linalg.expm(a * 0.3)
        np.testing.assert_allclose(got_init[300, j], abs(phi[0, 0]) * 0.01 + abs(phi[0, 1]) * 0.02, rtol=1e-9)
    for bad in (["--samples", "0"], ["--samples", "-5"], ["--chunk", "x"], ["--no-such-option"]):
        assert run_cli(cost_floor.main, bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in err[0]


def test_tube_split_adds_up_and_its_design_step_is_attained(two_rate_diag, capsys, monkeypatch, tmp_path):
    """tube.split: at each joint's peak the recursion's parts, each computed alone, add up to
    the recursion's bound computed with every input at once (the bound is linear in them),
    the smaller of the two bounds is the tube itself, and the design model's l1 gain from eta
    is 1/Kp to the quadrature's inflation, which a constant eta attains (e -> eta / Kp at
    rest); an underdamped joint's gain exceeds 1/Kp (its response changes sign), so the check
    can tell. The study's bad input is a one-line error (status 2) before any model is built."""
    import pathlib

    import scipy.linalg

    from studies import tube_budget
    from studies._cli import run_cli

    cfg, model, _ = two_rate_diag
    tb, rows = sim.apriori_tube(model, cfg, with_split=True)
    ns, dt = cfg.n_sub, cfg.ts / cfg.n_sub
    s_len = cfg.n_steps * ns
    q, qd, qdd = (np.asarray(a) for a in (model.ref.q, model.ref.qd, model.ref.qdd))
    d_sub = np.stack([q[1:] - q[:-1] - dt * qd[:-1] - dt**2 / 2 * qdd[:-1],
                      qd[1:] - qd[:-1] - dt * qdd[:-1]], -1)[:s_len]
    x0 = np.tile(np.deg2rad([cfg.init_e_deg, cfg.init_edot_deg]), (3, 1))
    g = model.ctrl.gains
    taps = tube.loop_taps(np.asarray(g.kp), np.asarray(g.kv), cfg.observer_alpha, cfg.observer_beta, dt, s_len,
                          np.full(3, np.deg2rad(cfg.noise_deg)), d_sub, x0, np.asarray(model.bounds.eps0))
    whole = tube.loop_bounds(taps, np.repeat(np.asarray(model.bounds.mismatch_bound), ns, 0), np.repeat(tb.da, ns, 0))
    for j, r in enumerate(rows):
        i = int(round(r["t_peak_s"] / dt))
        assert tb.e[i, j] == tb.e[:, j].max()
        np.testing.assert_allclose(r["recursion_total"], whole[i, j, 0], rtol=1e-9)
        assert all(v >= 0 for v in (*r["recursion"].values(), *r["design"].values()))
        np.testing.assert_allclose(min(r["recursion_total"], r["design_total"]), tb.e[i, j], rtol=1e-9)
        np.testing.assert_allclose(r["gain_eta_to_e_x_kp"], 1.0, rtol=1.1e-3)
        assert r["gain_eta_to_e_x_kp"] >= 1.0
    for kp, kv, more in ((900.0, 60.0, False), (900.0, 12.0, True)):
        h, _ = tube.lumped_taps(kp, kv, 1e-3)
        a = np.array([[0.0, 1.0], [-kp, -kv]])
        reached = (scipy.linalg.expm(a * 4.0) - np.eye(2)) @ np.linalg.solve(a, np.array([0.0, 1.0]))
        np.testing.assert_allclose(reached[0], 1 / kp, rtol=1e-6)  # a constant unit eta from rest: e -> 1/Kp
        assert (h[:, 0].sum() * kp > 1.2) == more and h[:, 0].sum() * kp >= 1.0

    def no_build(*_a, **_k):
        raise AssertionError("the model was built before the input was checked")

    monkeypatch.setattr(sim, "build_model", no_build)
    literal = str(pathlib.Path(__file__).resolve().parents[1] / "configs" / "literal.toml")
    (tmp_path / "summary.json").write_text('{"config": [1], "tightness": {}}')
    (tmp_path / "n").mkdir()
    (tmp_path / "n" / "summary.json").write_text('{"config": {}, "tracking_bound_apriori_deg": {"bucket": 1}, '
                                                 '"tightness": {"apriori_ratio": {"boom": null}, '
                                                 '"eta_halfwidth_ratio_peak": {}}}')
    for bad, says in ((["--run", str(tmp_path)], "not a worst_case summary"),
                      (["--run", str(tmp_path / "n")], "not a worst_case summary"),
                      (["--run", "/nonexistent"], "no summary.json"), (["--config", "/nonexistent.toml"], "not found"),
                      (["--config", literal], "no a-priori tube"), (["--no-such-option"], "unrecognized"),
                      (["--run", "x", "--config", "y"], "not allowed")):
        assert run_cli(tube_budget.main, bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in err[0] and says in err[0], err


def test_period_payload_part_takes_the_models_own_payload(arm, two_rate_diag):
    """A70 (exjax.eta_period): with the payload the controller's model took over the period in
    [lo, hi], the payload part's premise in each cell [m_a, m_b] of true payloads narrows to
    max(m_b - lo, hi - m_a). (1) At one pose, over random true payloads in [0, cap], model
    payloads in [lo, hi] with |dm| within the premise and |a| inside alpha, the realised
    |D(m)^-1 (P a + n_1)| |dm| never exceeds the narrowed part and attains it within 10 % at a
    corner (the grid's 10 % and the cell's two ends aside); (2) on the default model,
    period_bound with the range [0, cap] is the bound without it, and a narrow range takes off
    exactly the difference of the two parts."""
    import types

    import jax
    import jax.numpy as jnp

    from exjax import dynamics as dyn
    from exjax import eta_period as ep

    q, qd = np.array([0.35, -1.6, -1.4]), np.array([0.2, -0.4, 0.9])
    cfg = types.SimpleNamespace(**{**dataclasses.asdict(two_rate_config()), "n_sub": 1, "eta_window": 0}, n_steps=1)
    masses = np.linspace(0.0, 1900.0, 17)
    g, nn = (np.asarray(x) for x in ep._payload_mats(arm, q[None], qd[None], jnp.asarray(masses)))
    cells = ep.payload_cells(g, nn, masses, np.array([1200.0]), cfg, 1.0)
    alpha, lo, hi = np.array([12.0, 20.0, 90.0]), 250.0, 400.0
    post = np.minimum(cells.prem[0], np.maximum(masses[1:] - lo, hi - masses[:-1]))
    bound = np.asarray(ep.payload_part(cells, 0, jnp.asarray(post), jnp.asarray(alpha)))
    full = np.asarray(ep.payload_part(cells, 0, jnp.asarray(cells.prem[0]), jnp.asarray(alpha)))
    p1 = np.asarray(dyn.mass_matrix(arm, q, 1.0) - dyn.mass_matrix(arm, q, 0.0))
    n1 = np.asarray(dyn.bias_forces(arm, q, qd, 1.0) - dyn.bias_forces(arm, q, qd, 0.0))

    def realised(a, m, m_use):
        return jnp.abs(jnp.linalg.solve(dyn.mass_matrix(arm, q, m), p1 @ a + n1)) * jnp.abs(m - m_use)

    rng = np.random.default_rng(5)
    m = rng.uniform(0.0, 1900.0, 6000)
    m_use = np.clip(rng.uniform(lo, hi, 6000), m - 1200.0, m + 1200.0)  # inside the premise
    a = rng.uniform(-1, 1, (6000, 3)) * alpha
    val = np.asarray(jax.vmap(realised)(jnp.asarray(a), jnp.asarray(m), jnp.asarray(m_use)))
    assert np.all(val <= bound * (1 + 1e-12))
    assert np.all(bound < 0.75 * full)  # the narrowing is real here: a light model payload, a 1200 kg premise
    # the corners: each grid payload against the far end of [lo, hi], a at the sign-matched corner
    for i in range(3):
        best = 0.0
        for mm in masses:
            d_inv = np.linalg.inv(np.asarray(dyn.mass_matrix(arm, q, mm)))
            a_c = alpha * np.sign((d_inv @ p1)[i]) * np.sign((d_inv @ n1)[i])
            for mu in (lo, hi):
                if abs(mm - mu) <= 1200.0:
                    best = max(best, float(realised(jnp.asarray(a_c), mm, mu)[i]))
        assert best >= 0.9 * bound[i] / 1.1, (i, best, bound[i])
    # (2) the default model's cells are the payload share of post_gain and post_const
    _, model, _ = two_rate_diag
    b, k = model.bounds, 45
    sums = np.zeros((3, 3, model.est.normals.shape[0]))
    w_prior = np.zeros((3, model.est.normals.shape[0]))
    alpha = np.array([20.0, 30.0, 120.0])
    cap = float(b.post_payload.masses[-1])
    base = ep.period_bound(b, w_prior, k, alpha, sums)
    np.testing.assert_allclose(np.asarray(ep.period_bound(b, w_prior, k, alpha, sums, None, (0.0, cap)).mismatch),
                               np.asarray(base.mismatch), rtol=1e-9)
    narrow = ep.period_bound(b, w_prior, k, alpha, sums, None, (lo, hi))
    c = b.post_payload
    post = np.minimum(c.prem[k], np.maximum(c.masses[1:] - lo, hi - c.masses[:-1]))
    drop = np.asarray(ep.payload_part(c, k, c.prem[k], alpha) - ep.payload_part(c, k, jnp.asarray(post), alpha))
    assert np.all(drop > 0)
    cand = np.asarray(b.post_const[k] + b.post_gain[k] @ alpha)
    np.testing.assert_allclose(np.asarray(narrow.mismatch), np.minimum(cand - drop, np.asarray(b.mismatch_bound[k])),
                               rtol=1e-8)
