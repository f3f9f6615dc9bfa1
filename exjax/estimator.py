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
    h_next: jnp.ndarray  # (n, 3, M) the prediction for step k + 1, shifted by delta_a_k


def replay(tmpl: sets.Template, init, phi, gam, w_seq, lo_seq, hi_seq, da_seq, c0_seq=None) -> Replay:
    """The estimator's recursion on recorded inputs, with any Omega_eta: per step k, ``update``
    on the strip [lo_k, hi_k], then ``predict`` with B_d Omega_eta's supports w_k (3, M) and
    ``shift`` by the applied delta_a_k (known inputs, recorded by the loop). The loop's own
    recursion (``loop.rollout``) with w_k = the supports it used reproduces its sets
    (tested); with another Omega_eta it gives the sets that bound would have given on the same
    measurements and corrections (``studies.cost_floor``: the best an interval class can do)."""
    n = lo_seq.shape[0]
    c0_seq = jnp.zeros((n, 3, 2)) if c0_seq is None else c0_seq

    def step(h_pred, xs):
        w, lo, hi, da, c0 = xs
        post = update(tmpl, h_pred, lo, hi)
        h_next = shift(tmpl, predict(tmpl, post.h, phi, c0, w), gam, da)
        return h_next, (post, h_next)

    _, (post, h_next) = jax.lax.scan(step, init, (w_seq, lo_seq, hi_seq, da_seq, c0_seq))
    return Replay(post, h_next)
