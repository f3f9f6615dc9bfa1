"""The information-set estimator of the outer loop (paper (14)-(16)), per joint.

Each joint's set Omega of (e, e_dot) is stored by its support values over a fixed
template of directions (``exjax.sets``). One control step:

- ``update``: intersect the predicted set with the measurement strip |e - e_meas| <= N
  (the posterior Omega_r), restart from the strip where the data contradict the bounds
  (an empty intersection, flagged), and read off its extents and point estimate;
- ``predict``: map Omega_r through the design model, Phi Omega_r + c0 + B_d Omega_eta;
- ``shift``: move the prediction by the correction Gam delta_a once delta_a is chosen.

The soundness checks (is the true state in its set?) live in ``exjax.monitor``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exjax import sets


class Posterior(NamedTuple):
    h: jnp.ndarray  # (3, M) support values of Omega_r
    empty: jnp.ndarray  # (3,) the intersection was empty (data contradicting the bounds)
    x_hat: jnp.ndarray  # (3, 2) point estimate (e, e_dot): the centre of the extents
    track_bound: jnp.ndarray  # (3,) largest |e| in Omega_r
    edot_halfwidth: jnp.ndarray  # (3,) half the e_dot extent of Omega_r


def update(tmpl: sets.Template, h_pred, lo, hi) -> Posterior:
    """The posterior after a measurement: Omega_r = prediction cut by the strip [lo, hi] of e."""
    h_r, empty = jax.vmap(sets.intersect_strip, (None, 0, 0, 0))(tmpl, h_pred, lo, hi)
    # An empty set means the data contradict the bounds: flagged, then restart from the
    # strip times the prediction's e_dot range.
    ext_pred = jax.vmap(sets.extent, (None, 0))(tmpl, h_pred)
    reset = jax.vmap(lambda l, u, a, b: sets.box_supports(tmpl, jnp.stack([l, a]), jnp.stack([u, b])))(
        lo, hi, ext_pred[2], ext_pred[3])
    h_r = jnp.where(empty[:, None], reset, h_r)
    ext = jax.vmap(sets.extent, (None, 0))(tmpl, h_r)
    x_hat = jnp.stack([0.5 * (ext[0] + ext[1]), 0.5 * (ext[2] + ext[3])], axis=-1)
    return Posterior(h_r, empty, x_hat, jnp.maximum(-ext[0], ext[1]), 0.5 * (ext[3] - ext[2]))


def predict(tmpl: sets.Template, h_r, phi, c0, w_support):
    """Phi Omega_r + c0 + B_d Omega_eta (before the correction delta_a)."""
    return jax.vmap(sets.linear_map, (None, 0, 0, 0))(tmpl, h_r, phi, c0) + w_support


def shift(tmpl: sets.Template, h0, gam, da):
    """The prediction moved by -Gam delta_a: the set the next measurement will cut."""
    return h0 - (gam @ tmpl.normals.T) * da[:, None]


class Replay(NamedTuple):
    """The recursion re-run on recorded inputs (``replay``), per control step (leading axis n)."""
    post: Posterior  # every field with a leading axis n
    h_next: jnp.ndarray  # (n, 3, M) the prediction for step k + 1, shifted by delta_a_k (and cut, A61)
    h_cost: jnp.ndarray  # (n, 3, M) the same before the e_dot cut: what the step's cost bound is taken over


def replay(tmpl: sets.Template, init, phi, gam, w_seq, lo_seq, hi_seq, da_seq, c0_seq=None, rate_seq=None) -> Replay:
    """The estimator's recursion on recorded inputs, with any Omega_eta: per step k, ``update``
    on the strip [lo_k, hi_k], then ``predict`` with B_d Omega_eta's supports w_k (3, M) and
    ``shift`` by the applied delta_a_k (known inputs, recorded by the loop). The loop's own
    recursion (``loop.rollout``) with w_k = the supports it used reproduces its sets
    (tested); with another Omega_eta it gives the sets that bound would have given on the same
    measurements and corrections (``studies.cost_floor``: the best an interval class can do).
    rate_seq (n, 2, 3): the e_dot intervals the loop cut each prediction by (A61, ``cut_rate``;
    +-inf where none)."""
    n = lo_seq.shape[0]
    c0_seq = jnp.zeros((n, 3, 2)) if c0_seq is None else c0_seq
    rate_seq = jnp.broadcast_to(jnp.asarray([[-jnp.inf], [jnp.inf]]), (n, 2, 3)) if rate_seq is None else rate_seq

    def step(h_pred, xs):
        w, lo, hi, da, c0, rate = xs
        post = update(tmpl, h_pred, lo, hi)
        h_cost = shift(tmpl, predict(tmpl, post.h, phi, c0, w), gam, da)
        h_next, _ = cut_rate(tmpl, h_cost, rate[0], rate[1])
        return h_next, (post, h_next, h_cost)

    _, (post, h_next, h_cost) = jax.lax.scan(step, init, (w_seq, lo_seq, hi_seq, da_seq, c0_seq, rate_seq))
    return Replay(post, h_next, h_cost)


def _known_terms(accel, q_plan, qd_plan, dt, idx):
    """(P at the substeps ``idx`` (K, 3), V_n (3,)): the sums of the known terms of the error
    recursion from the period's start (``rate_interval``), in closed form,
    P_j = sum_{l<j} (q_d,l+1 - q_d,l - dt qd_d,l - dt^2/2 a_l + dt (j - 1 - l) dv_l) and
    V_n = sum_l dv_l, dv_l = qd_d,l+1 - qd_d,l - dt a_l: two products with constant (K, n)
    weights (a cumulative sum is a quadratic reduce-window on CPU)."""
    n = accel.shape[0]
    dv = qd_plan[1:] - qd_plan[:-1] - dt * accel
    c = q_plan[1:] - q_plan[:-1] - dt * qd_plan[:-1] - 0.5 * dt**2 * accel
    j, l = np.asarray(idx)[:, None], np.arange(n)[None, :]
    w1, w2 = (l < j).astype(float), np.where(l < j, j - 1 - l, 0).astype(float) * dt
    return jnp.asarray(w1) @ c + jnp.asarray(w2) @ dv, jnp.sum(dv, axis=0)


RATE_WINDOWS = (2, 3, 5, 8, 12, 18, 27, 40, 60, 99)
"""[substeps] the windows of ``rate_interval``, back from the period's last angle sample: the
best is about 2 sqrt(N / M) (5 to 40 ms here); every one is sound, and their intersection is used."""


def rate_interval(e_meas_sub, accel, q_plan, qd_plan, dt, noise, m_bound, round_out=1e-12):
    """(lo, hi) (3,): an interval that holds the true e_dot at the period's end, from the
    period's 1 ms angle samples and the accelerations the inner loop commanded (A61;
    docs/estimator.md, "The period's angle samples").

    With e = q_d - q and a held over each substep, e_{j+1} = e_j + dt ed_j + (q_d,j+1 - q_d,j
    - dt qd_d,j) - dt^2/2 a_j + r_e,j and ed_{j+1} = ed_j + (qd_d,j+1 - qd_d,j) - dt a_j + r_v,j,
    exactly. The known terms summed (P_j, V_j) leave z = e - P, zd = ed - V a double
    integrator driven by the residuals alone, |r_v| <= M dt and |r_e| <= M dt^2 / 2 when
    |a - qdd| <= M at every integrator stage (RK4, Heun, midpoint, Ralston3). Over the last L
    substeps, |zd_n - (z_b - z_a) / (L dt)| <= M dt (L + 4) / 2 (b = n - 1, a = b - L), and the
    samples hold z to +- N each. So e_dot at the end lies in
    V_n + (zm_b - zm_a) / (L dt) +- (2 N / (L dt) + M dt (L + 4) / 2) for every L.

    e_meas_sub (n, 3): q_d - the angle sample at each substep's start; accel (n, 3) the
    commanded a; q_plan, qd_plan (n + 1, 3) the plan on the period's grid; noise (3,) N;
    m_bound (3,) M over the period."""
    n = accel.shape[0]
    lags = np.asarray([w for w in RATE_WINDOWS if w < n])
    idx = np.concatenate([[n - 1], n - 1 - lags])
    p, v_n = _known_terms(accel, q_plan, qd_plan, dt, idx)
    zm = e_meas_sub[idx] - p  # (1 + W, 3): the last sample, then the windows' first
    tau = lags[:, None] * dt
    mid = (zm[0] - zm[1:]) / tau
    half = (2 * noise + 2 * round_out) / tau + m_bound * dt * (lags[:, None] + 4) / 2
    return jnp.max(mid - half, axis=0) + v_n, jnp.min(mid + half, axis=0) + v_n


def cut_rate(tmpl: sets.Template, h, lo, hi):
    """(supports (3, M), empty (3,)): each joint's set cut by lo <= e_dot <= hi, the one slab
    c = (0, 1) of ``cut_slabs`` (an empty or not finite cut leaves the set as it was)."""
    return cut_slabs(tmpl, h, np.array([[0.0, 1.0]]), lo[None], hi[None])


SAMPLE_LAGS = (1, 2, 3, 4, 6, 9, 14, 22)
"""[substeps] which of the period's samples ``sample_slabs`` turns into slabs: L substeps before its end."""


def sample_slabs(e_meas_sub, accel, q_plan, qd_plan, dt, noise, m_bound, round_out=1e-12):
    """(c (K, 2), lo (K, 3), hi (K, 3)): slabs lo <= c . (e, e_dot) <= hi at the period's end,
    one per sample L substeps before it (A62). From the exact recursion of ``rate_interval``,
    z_j = z_n - L dt zd_n + R with |R| <= M dt^2 L (L + 2) / 2, and the sample holds z_j to
    +- N, so e_n - L dt ed_n lies in zm_j + P_n - L dt V_n +- (N + M dt^2 L (L + 2) / 2)."""
    n = accel.shape[0]
    lags = np.asarray([w for w in SAMPLE_LAGS if w <= n])
    tau = lags[:, None] * dt  # (K, 1)
    p, v_n = _known_terms(accel, q_plan, qd_plan, dt, np.concatenate([[n], n - lags]))
    mid = e_meas_sub[n - lags] - p[1:] + p[0] - tau * v_n
    half = noise + round_out + m_bound * dt**2 * lags[:, None] * (lags[:, None] + 2) / 2
    return np.stack([np.ones_like(tau[:, 0]), -tau[:, 0]], axis=-1), mid - half, mid + half


def cut_slabs(tmpl: sets.Template, h, c, lo, hi):
    """(supports (3, M), empty (3,)): each joint's set cut by every slab in turn
    (``sets.intersect_slab``); a cut that is empty or not finite is skipped (empty flagged)."""
    flag = jnp.zeros(h.shape[0], bool)
    for k in range(c.shape[0]):
        ok = jnp.isfinite(lo[k]) & jnp.isfinite(hi[k])
        lo_s, hi_s = jnp.where(ok, lo[k], -1.0), jnp.where(ok, hi[k], 1.0)  # finite stand-ins: no NaN in either branch
        cut, empty = jax.vmap(sets.intersect_slab, (None, 0, None, 0, 0))(tmpl, h, jnp.asarray(c[k]), lo_s, hi_s)
        h = jnp.where((ok & ~empty)[:, None], cut, h)
        flag = flag | (ok & empty)
    return h, flag
