"""Error dynamics of the two-rate inner alpha-beta observer, and the bounds they give.

The inner loop (``simulate.rollout``, two-rate) predicts its angle and rate over one
substep dt with the acceleration it commanded, then corrects with the noisy angle
(``predict`` and ``correct``, the one implementation the loop runs and ``matrices`` reads):

    th_p = th + dt thd + dt^2/2 a,   thd_p = thd + dt a
    th+  = th_p + alpha r,           thd+  = thd_p + beta/dt r,   r = q + n - th_p.

With eps = (th - q, thd - qd) the observer error after the correction at substep i,
m(s) = a_{i-1} - qdd(s) the commanded-minus-realised acceleration over the substep
before it, and n_i the angle noise:

    eps_i = A eps_{i-1} + K u_{i-1} + b_n n_i,     A = K F,
    u = (int_0^dt (dt - s) m(s) ds, int_0^dt m(s) ds),
    F = [[1, dt], [0, 1]],  K = [[1 - alpha, 0], [-beta/dt, 1]],  b_n = (alpha, beta/dt).

This is exact (no linearisation): the observer is linear and m collects everything
else. The disturbance of the design model (8) is eta_i = m_i + Kp eps0_i + Kv eps1_i,
so with |n| <= N and |m| <= M the observer part is bounded by the l1 norms of these
impulse responses (``observer_pad``), a peak-to-peak bound that holds for every noise
and mismatch sequence inside its bounds, not only for the sampled ones.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Responses(NamedTuple):
    """Impulse responses of eps (lags 0..L-1), each (L, 2): row l is the response at
    substep i to an input at substep i - l (noise) or in the substep i - 1 - l (m)."""

    noise: np.ndarray  # to n = 1
    m_pos: np.ndarray  # to u = (1, 0)
    m_vel: np.ndarray  # to u = (0, 1)
    init: np.ndarray  # (L, 2, 2): A^l K, the response to the first predicted error


def predict(th, thd, a, dt):
    """The observer's prediction over one substep with the acceleration it commanded."""
    return th + dt * thd + 0.5 * dt**2 * a, thd + dt * a


def correct(th_p, thd_p, y, alpha, beta, dt):
    """The correction with the measured angle y (the residual r = y - th_p)."""
    r = y - th_p
    return th_p + alpha * r, thd_p + beta / dt * r


def matrices(alpha: float, beta: float, dt: float):
    """(A = K F, K, b_n) of the error dynamics, read off ``predict`` and ``correct`` (both
    linear) on unit vectors: the loop and the bounds use one implementation of the filter."""
    f = np.stack([np.array(predict(*e, 0.0, dt)) for e in np.eye(2)], axis=1)
    k = np.stack([np.array(correct(*e, 0.0, alpha, beta, dt)) for e in np.eye(2)], axis=1)
    bn = np.array(correct(0.0, 0.0, 1.0, alpha, beta, dt))
    return k @ f, k, bn


def responses(alpha: float, beta: float, dt: float, rel_tol: float = 1e-15, max_len: int = 100_000) -> Responses:
    """Impulse responses, truncated where ||A^l|| has fallen below rel_tol (the rest of
    the l1 sums is then below rel_tol / (1 - |lambda|) of the first term)."""
    a, k, bn = matrices(alpha, beta, dt)
    rho = max(abs(np.linalg.eigvals(a)))
    if rho >= 1.0:
        raise ValueError(f"the inner observer is not stable (spectral radius {rho:.6f})")
    powers = [np.eye(2)]
    while np.linalg.norm(powers[-1], 2) > rel_tol and len(powers) < max_len:
        powers.append(a @ powers[-1])
    p = np.stack(powers)  # (L, 2, 2)
    pk = p @ k
    return Responses(noise=p @ bn, m_pos=pk[:, :, 0], m_vel=pk[:, :, 1], init=pk)


def _causal_conv(taps, x):
    """y_i = sum_l taps_l x_{i-l} for i = 0..len(x)-1 (x = 0 before the start)."""
    return jnp.convolve(x, taps, mode="full")[: x.shape[0]]


def _tap_gains(resp: Responses, kp, kv, dt):
    """Per-tap |c . response| for c = (kp, kv) per joint: (noise (L, 3), mismatch (L, 3)).

    For m the tap bounds int_0^dt |c . A^l K (dt - s, 1)| ds from above by
    |c . A^l K e_0| dt^2 / 2 + |c . A^l K e_1| dt, whatever the sign changes in s."""
    w = jnp.stack([jnp.asarray(kp), jnp.asarray(kv)], axis=-1)  # (3, 2)
    g_n = jnp.abs(jnp.asarray(resp.noise) @ w.T)
    g_m = jnp.abs(jnp.asarray(resp.m_pos) @ w.T) * dt**2 / 2 + jnp.abs(jnp.asarray(resp.m_vel) @ w.T) * dt
    return w, g_n, g_m


def observer_pad(resp: Responses, kp, kv, m_sub, noise, eps0, dt):
    """Per-substep bound on |c . eps_i| for every joint, c = (kp, kv) or any weights.

    m_sub: (S, 3) bound on |m| in each substep (index i: the substep [t_i, t_i+1]);
    noise: (3,) bound on |n|; eps0: (3, 2) bound on the first predicted error |eps_p(0)|.
    Returns (S, 3). Differentiable in kp, kv (and m_sub).
    """
    w, g_n, g_m = _tap_gains(resp, kp, kv, dt)
    s = m_sub.shape[0]
    length = g_n.shape[0]
    cum_n = jnp.cumsum(g_n, axis=0)
    n_term = noise * cum_n[jnp.minimum(jnp.arange(s), length - 1)]
    # m of substep i-1-l reaches substep i through tap l: shift m by one substep
    m_prev = jnp.concatenate([jnp.zeros((1, 3), m_sub.dtype), m_sub[:-1]], axis=0)
    m_term = jnp.stack([_causal_conv(g_m[:, j], m_prev[:, j]) for j in range(3)], axis=1)
    g_0 = jnp.abs(jnp.einsum("jr,lrs->ljs", w, jnp.asarray(resp.init)))  # (L, 3, 2)
    i_term = jnp.einsum("ljs,js->lj", g_0, eps0)
    i_term = jnp.concatenate([i_term, jnp.zeros((max(s - length, 0), 3), i_term.dtype)])[:s]
    return n_term + m_term + i_term


def l1_gains(resp: Responses, kp, kv, dt):
    """(noise gain, mismatch gain) per joint: the steady-state peak of |kp eps0 + kv eps1|
    per unit |n| and per unit |m|."""
    _, g_n, g_m = _tap_gains(resp, kp, kv, dt)
    return jnp.sum(g_n, axis=0), jnp.sum(g_m, axis=0)
