"""Constructed worst-case angle noise (two-rate): the sequence inside |n| <= N that drives
one quantity hardest at one chosen substep.

With the plant following the command (m = 0) and delta_a held, the inner loop is linear in
the noise: the observer's error eps_i = A eps_{i-1} + b_n n_i (``exjax.observer``), the
acceleration error it commands c . eps_i with c = (Kp, Kv), and the tracking error of the
design model (8) with the acceleration held over each substep,

    e_{i+1} = e_i + dt v_i + dt^2/2 acc_i,   v_{i+1} = v_i + dt acc_i,
    acc_i = -Kp e_i - Kv v_i + c . eps_i.

So a quantity y at substep t (the observer's part of eta, e, or e_dot) is sum_l h_l n_{t-l}
with the impulse response h (``responses``), and the noise n_{t-l} = s N sign(h_l) drives
s y_t to N sum_l |h_l|, the most any noise inside the bound can (``construct``). In the full
loop the mismatch, the soil, delta_a and the set estimator react as well: these are
candidates whose exact effect the rollout measures, found by construction instead of luck
(random uniform noise reaches about a tenth of this part: its sum is a random walk).
"""
from __future__ import annotations

import numpy as np

from exjax import observer as obs_mod

QUANTITIES = ("eta", "e", "edot")  # the observer's part of eta, the tracking error, its rate


def responses(alpha: float, beta: float, kp, kv, dt: float, length: int, rel_tol: float = 1e-9):
    """{quantity: (L, 3)} row l: the response at substep i to a unit noise at substep i - l
    (e and e_dot at the start of substep i, eta's observer part during it), each truncated
    after the last lag whose tail still holds more than rel_tol of its l1 norm (L <= length)."""
    a_obs, _, bn = obs_mod.matrices(alpha, beta, dt)
    kp, kv = np.broadcast_to(np.asarray(kp, float), (3,)), np.broadcast_to(np.asarray(kv, float), (3,))
    eps = np.tile(bn[:, None], (1, 3))  # (2, 3): lag 0, the noise enters at its own correction
    e, v = np.zeros(3), np.zeros(3)
    out = {q: np.zeros((length, 3)) for q in QUANTITIES}
    for lag in range(length):
        w = kp * eps[0] + kv * eps[1]
        out["eta"][lag], out["e"][lag], out["edot"][lag] = w, e, v
        acc = -kp * e - kv * v + w
        e, v = e + dt * v + 0.5 * dt**2 * acc, v + dt * acc
        eps = a_obs @ eps
    return {q: _truncate(h, rel_tol) for q, h in out.items()}


def _truncate(h, rel_tol):
    """h (length, 3) cut after the last lag whose tail still holds more than rel_tol of its l1 norm."""
    tail = np.cumsum(np.abs(h[::-1]), axis=0)[::-1]  # tail[l] = sum_{l' >= l} |h_l'|
    keep = tail > rel_tol * tail[0]
    return h[: max(int(keep.any(axis=1).nonzero()[0].max()) + 1, 1)]


def rate_taps(alpha: float, beta: float, dt: float, length: int, rel_tol: float = 1e-9):
    """(L, 3) row l: the inner observer's rate error (thd - qd) at substep i from a unit noise at
    substep i - l, with the plant following its command (m = 0), truncated as ``responses``. The
    observer's error does not depend on the loop's gains; the relay pattern aims it."""
    a_obs, _, bn = obs_mod.matrices(alpha, beta, dt)
    eps, h = np.asarray(bn, float), np.zeros(length)
    for lag in range(length):
        h[lag] = eps[1]
        eps = a_obs @ eps
    return _truncate(np.tile(h[:, None], (1, 3)), rel_tol)


def relay_signs(j_tip, qd):
    """(3,) the sign per joint of the rate error that turns the estimated tip velocity J (qd + eps1)
    most against the true one J qd (j_tip: (2, 3) [m/rad], qd: (3,) [rad/s]): eps1_j of sign
    -sgn((J^T J qd)_j) at its largest. Then the computed torque's soil force, which takes its
    direction from the estimated tip velocity (soil_ff = estimated), turns against the plant's: the
    reversal at which the soil part of Omega_eta is attained (docs/estimator.md)."""
    g = np.asarray(j_tip, float).T @ (np.asarray(j_tip, float) @ np.asarray(qd, float))
    return np.where(g > 0, -1.0, 1.0)


def gain(taps, t_star):
    """(3,) sum_l |h_l| over the lags the dig has before substep t_star (per joint)."""
    t = np.broadcast_to(np.asarray(t_star), (3,))
    return np.array([np.abs(taps[: int(t[j]) + 1, j]).sum() for j in range(3)])


def construct(noise, taps, t_star, sign, bound, joints=(0, 1, 2)):
    """A copy of the realisation's noise (n_steps, n_sub, 3) with joint j's values at the
    substeps t*_j - l (0 <= l < L) set to sign_j bound_j sgn(h_l) (+ where h_l = 0), so its
    quantity at substep t*_j is driven by sign_j bound_j sum_l |h_l|; the rest, and the
    joints not in ``joints``, kept. t_star, sign: (3,) global substep indices (k n_sub + j) and +-1."""
    out = np.array(noise, dtype=float)
    n_steps, n_sub, _ = out.shape
    flat = out.reshape(n_steps * n_sub, 3)
    bound = np.broadcast_to(np.asarray(bound, float), (3,))
    for j in joints:
        t = int(t_star[j])
        if not 0 <= t < flat.shape[0]:
            raise ValueError(f"target substep {t} outside the dig's 0..{flat.shape[0] - 1}")
        lags = np.arange(min(taps.shape[0], t + 1))
        flat[t - lags, j] = np.sign(sign[j]) * bound[j] * np.where(taps[lags, j] >= 0, 1.0, -1.0)
    return flat.reshape(out.shape)


def reach(taps, n_total, bound):
    """(n_total, 3) the most the pattern can add at each substep: bound sum_{l <= t} |h_l|
    (less near the dig's start, where the window is cut short)."""
    c = np.cumsum(np.abs(taps), axis=0)
    return np.broadcast_to(np.asarray(bound, float), (3,)) * c[np.minimum(np.arange(n_total), c.shape[0] - 1)]


def targets(q_sub, period=None, boost=None):
    """(t*, sign), each (3,), from one realisation's per-substep quantity q_sub (n_steps,
    n_sub, 3): per joint the substep of its largest |q| (within control period ``period``,
    or over the dig), with ``boost`` (n_steps n_sub, 3) added before the largest is taken
    (``reach``: where the pattern can add most), and the sign q has there (to push it
    further the same way)."""
    n_steps, n_sub, _ = q_sub.shape
    flat = np.asarray(q_sub, float).reshape(n_steps * n_sub, 3)
    lo, hi = (0, flat.shape[0]) if period is None else (period * n_sub, (period + 1) * n_sub)
    score = np.abs(flat) + (0.0 if boost is None else np.asarray(boost, float))
    t = lo + np.argmax(score[lo:hi], axis=0)
    s = np.sign(flat[t, np.arange(3)])
    return t, np.where(s == 0, 1.0, s)
