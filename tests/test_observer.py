"""The inner observer's error model and its l1 bound (exjax.observer), against an
independent simulation of the alpha-beta recursion written out here."""
import jax.numpy as jnp
import numpy as np
import pytest

from exjax import observer as ob

ALPHA, BETA, DT = 0.05, 0.002, 1e-3
KP, KV = 900.0, 60.0


def run_observer(q, qdd_fine, noise, a_cmd, th0, thd0, a0, fine):
    """The alpha-beta observer of simulate.rollout on a true motion given on a fine grid
    (fine points per substep): returns eps = (th - q, thd - qd) after each correction."""
    th, thd, a_prev = th0, thd0, a0
    out = []
    h = DT / fine
    qd = q[1]
    pos, vel = q[0], qd
    for i in range(len(noise)):
        if i > 0:  # true motion over the substep before i: exact for piecewise-constant qdd
            for acc in qdd_fine[i - 1]:
                pos, vel = pos + h * vel + 0.5 * h * h * acc, vel + h * acc
        th = th + DT * thd + 0.5 * DT**2 * a_prev
        thd = thd + DT * a_prev
        r = pos + noise[i] - th
        th, thd = th + ALPHA * r, thd + BETA / DT * r
        out.append((th - pos, thd - vel))
        a_prev = a_cmd[i]
    return np.array(out)


def test_error_model_is_exact():
    """The linear recursion eps_i = A eps_{i-1} + K u + b_n n_i equals the observer."""
    rng = np.random.default_rng(0)
    n, fine = 60, 7
    a_cmd = rng.normal(size=n) * 5
    qdd = a_cmd[:, None] - rng.uniform(-3, 3, size=(n, fine))  # m(s) = a - qdd(s) varies within a substep
    noise = rng.uniform(-1e-2, 1e-2, size=n)
    eps = run_observer((0.3, 0.1), qdd, noise, a_cmd, 0.31, 0.12, 0.5, fine)
    a, k, bn = ob.matrices(ALPHA, BETA, DT)
    h = DT / fine
    s = (np.arange(fine) + 0.5) * h  # midpoints; m is constant on each fine interval
    e_pred = np.array([0.31 + DT * 0.12 + 0.5 * DT**2 * 0.5 - 0.3, 0.12 + DT * 0.5 - 0.1])
    e = k @ e_pred + bn * noise[0]
    np.testing.assert_allclose(eps[0], e, atol=1e-14)
    for i in range(1, n):
        m = a_cmd[i - 1] - qdd[i - 1]
        u = np.array([np.sum((DT - s) * m) * h, np.sum(m) * h])  # exact for piecewise-constant m
        e = a @ e + k @ u + bn * noise[i]
        np.testing.assert_allclose(eps[i], e, rtol=1e-9, atol=1e-13)


@pytest.fixture(scope="module")
def resp():
    return ob.responses(ALPHA, BETA, DT)


def test_l1_bound_is_attained_and_never_exceeded(resp):
    """Sign-matched worst-case inputs reach the bound; random bounded inputs stay below."""
    nb, mb = 1e-2, 3.0
    g_n, g_m = (float(v[0]) for v in ob.l1_gains(resp, jnp.full(3, KP), jnp.full(3, KV), DT))
    c = np.array([KP, KV])
    a, k, bn = ob.matrices(ALPHA, BETA, DT)
    length = len(resp.noise)
    # worst-case noise for the functional c . eps at the last substep: sign of its response
    worst_n = nb * np.sign(resp.noise[::-1] @ c)
    e = np.zeros(2)
    for i in range(length):
        e = a @ e + bn * worst_n[i]
    assert c @ e == pytest.approx(g_n * nb, rel=1e-9)
    # random inputs within the bounds never exceed the bound (2000 substeps, 20 sequences)
    rng = np.random.default_rng(1)
    for _ in range(20):
        e = np.zeros(2)
        peak = 0.0
        for i in range(2000):
            m = rng.choice([-mb, mb]) if rng.random() < 0.5 else rng.uniform(-mb, mb)
            e = a @ e + k @ np.array([0.5 * DT**2 * m, DT * m]) + bn * rng.uniform(-nb, nb)
            peak = max(peak, abs(c @ e))
        assert peak <= g_n * nb + g_m * mb
        assert peak > 0.1 * (g_n * nb + g_m * mb)  # random inputs are not far off either


def test_observer_pad_time_varying(resp):
    """The per-substep bound covers a worst case with a time-varying m bound and an
    initial error, and grows to the l1 gains."""
    s = 400
    m_sub = np.where(np.arange(s) < 200, 1.0, 10.0)[:, None].repeat(3, 1)
    noise = np.full(3, 1e-3)
    eps0 = np.full((3, 2), 1e-3)
    pad = np.asarray(ob.observer_pad(resp, jnp.full(3, KP), jnp.full(3, KV), jnp.asarray(m_sub),
                                     jnp.asarray(noise), jnp.asarray(eps0), DT))
    a, k, bn = ob.matrices(ALPHA, BETA, DT)
    c = np.array([KP, KV])
    rng = np.random.default_rng(2)
    for _ in range(10):
        e = k @ (eps0[0] * rng.choice([-1, 1], 2)) + bn * noise[0] * rng.choice([-1, 1])
        assert abs(c @ e) <= pad[0, 0] * (1 + 1e-12)
        for i in range(1, s):
            m = m_sub[i - 1, 0] * rng.choice([-1, 1])
            e = a @ e + k @ np.array([0.5 * DT**2 * m, DT * m]) + bn * noise[0] * rng.choice([-1, 1])
            assert abs(c @ e) <= pad[i, 0] * (1 + 1e-12)
    g_n, g_m = (float(v[0]) for v in ob.l1_gains(resp, jnp.full(3, KP), jnp.full(3, KV), DT))
    assert pad[-1, 0] <= g_n * 1e-3 + g_m * 10.0 + 1e-9 and pad[-1, 0] > pad[150, 0]


def test_unstable_observer_is_refused():
    with pytest.raises(ValueError, match="not stable"):
        ob.responses(0.05, 4.0, DT)  # outside 0 < beta < 4 - 2 alpha


def test_error_matrices_are_the_filter_the_loop_runs():
    """observer.matrices is read off predict/correct (the functions the loop runs); it must
    equal the closed form of the module's docstring, and the error recursion it states must
    follow a real predict/correct step on a moving joint."""
    import numpy as np

    from exjax import observer as ob

    alpha, beta, dt = 0.05, 0.002, 1e-3
    a, k, bn = ob.matrices(alpha, beta, dt)
    f = np.array([[1.0, dt], [0.0, 1.0]])
    k_ref = np.array([[1.0 - alpha, 0.0], [-beta / dt, 1.0]])
    np.testing.assert_allclose(k, k_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a, k_ref @ f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(bn, [alpha, beta / dt], rtol=0, atol=1e-15)
    # one step on a joint with constant true acceleration qdd and commanded a: eps+ = A eps + K u + b_n n
    rng = np.random.default_rng(0)
    q, qd, qdd, acmd, n = rng.normal(size=5)
    th, thd = q + 1e-3 * rng.normal(), qd + 1e-2 * rng.normal()
    q1, qd1 = q + dt * qd + 0.5 * dt**2 * qdd, qd + dt * qdd
    th1, thd1 = ob.correct(*ob.predict(th, thd, acmd, dt), q1 + n, alpha, beta, dt)
    m = acmd - qdd
    u = np.array([0.5 * dt**2 * m, dt * m])  # int (dt - s) m ds, int m ds
    eps1 = a @ np.array([th - q, thd - qd]) + k @ u + bn * n
    np.testing.assert_allclose([th1 - q1, thd1 - qd1], eps1, rtol=1e-9, atol=1e-12)
