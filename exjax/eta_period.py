"""The estimator's Omega_eta period by period, from the acceleration the controller commanded
(A60; docs/estimator.md, "The period's Omega_eta").

The structured method's payload and rigid-body parts of M are linear in the commanded
acceleration a, which the a-priori bound (``exjax.disturbance``) takes over the stated box
|a| <= accel_bound. The controller knows the a it commanded; once a period has run, its
largest |a_j| per joint bounds those parts more tightly, and the estimator's prediction for
the next control step uses that Omega_eta. The a-priori one stays for what must be fixed
before the period: delta_a's min-max and its cost bound, and the a-priori tube.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exjax import dynamics as dyn
from exjax.config import Config
from exjax.corners import window_max
from exjax.disturbance import CORNERS, premise_limits, soil_mismatch_bound
from exjax.payload import N_MASS, cell_max, payload_cell_premise, payload_error_bound, payload_grid
from exjax.params import Arm, Soil


@jax.jit
def _payload_mats(arm: Arm, q, qd, masses):
    """(n_mass, S, 3, 3), (n_mass, S, 3): at every pose and true payload, |D(m)^-1 P| and
    |D(m)^-1 n_1| (``payload_mismatch_bound``'s gain, split by |a|)."""
    def at(qi, qdi):
        p = dyn.mass_matrix(arm, qi, 1.0) - dyn.mass_matrix(arm, qi, 0.0)
        b = dyn.bias_forces(arm, qi, qdi, 1.0) - dyn.bias_forces(arm, qi, qdi, 0.0)

        def one(m):
            d_inv = jnp.linalg.inv(dyn.mass_matrix(arm, qi, m))
            return jnp.abs(d_inv @ p), jnp.abs(d_inv @ b)

        return jax.vmap(one)(masses)

    g, nn = jax.vmap(at)(q, qd)
    return jnp.moveaxis(g, 1, 0), jnp.moveaxis(nn, 1, 0)


@jax.jit
def _state_mats(arm: Arm, q, qd, m, grid, e0, e1):
    """(S, 3, 3), (S, 3): at every pose, the elementwise max over the observer-error box's
    corners and the payload grid of |D^-1 (D(q) - D(th))| and |D^-1 (CG(q, qd) - CG(th, thd))|
    (``state_mismatch_bound``'s torque, split by |a|)."""
    signs = jnp.asarray(CORNERS)

    def at(qi, qdi, mi):
        d_inv = jax.vmap(lambda mm: jnp.linalg.inv(dyn.mass_matrix(arm, qi, mm)))(grid)  # (5, 3, 3)
        dd = jax.vmap(lambda s0: dyn.mass_matrix(arm, qi, mi) - dyn.mass_matrix(arm, qi + s0 * e0, mi))(signs)
        cg = jax.vmap(jax.vmap(lambda s0, s1: dyn.coriolis_gravity(arm, qi, qdi, mi) - dyn.coriolis_gravity(
            arm, qi + s0 * e0, qdi + s1 * e1, mi), (None, 0)), (0, None))(signs, signs).reshape(-1, 3)
        return (jnp.max(jnp.abs(jnp.einsum("gjl,clm->gcjm", d_inv, dd)), axis=(0, 1)),
                jnp.max(jnp.abs(jnp.einsum("gjl,cl->gcj", d_inv, cg)), axis=(0, 1)))

    return jax.vmap(at)(q, qd, m)


class PayloadCells(NamedTuple):
    """The payload part of the period's M cell by cell of the true payloads (A70): with prem the
    a-priori premise on |dm| in each cell, the part in ``posterior_affine``'s gain and const is
    max_c prem_c gain_c @ alpha + max_c prem_c const_c. gain (n, C, 3, 3) and const (n, C, 3) per
    kg (margins and the grids' 10 % in), prem (n, C) [kg], masses (C + 1,) the cells' ends [kg]."""
    gain: jnp.ndarray
    const: jnp.ndarray
    prem: jnp.ndarray
    masses: jnp.ndarray


def no_payload_cells(n: int) -> PayloadCells:
    """A method without the split: every cell zero, so the period's bound is unchanged."""
    return PayloadCells(np.zeros((n, 1, 3, 3)), np.zeros((n, 1, 3)), np.zeros((n, 1)), np.array([0.0, 1.0]))


def payload_part(cells: PayloadCells, k, prem, alpha):
    """(3,) the payload part of period k's M at the per-cell premise prem (C,)."""
    return (jnp.max(prem[:, None, None] * cells.gain[k], axis=0) @ alpha
            + jnp.max(prem[:, None] * cells.const[k], axis=0))


def payload_cells(g_pay, n_pay, masses, pe, cfg: Config, scale: float) -> PayloadCells:
    """The payload part per cell of true payloads (A70) from g_pay (n_mass, n, 3, 3) = |D(m)^-1 P|
    and n_pay (n_mass, n, 3) = |D(m)^-1 n_1| at the ``masses``: each cell takes the larger of
    its two ends, x 1.1 for the grid (as ``cell_max``) x ``scale`` (the margin); the a-priori
    premise per cell ``payload_cell_premise``. Where a premise is not finite, zero cells
    (``no_payload_cells``: the period's bound is then not narrowed by them)."""
    prem = payload_cell_premise(pe, masses, cfg).T  # (n, C)
    if not np.all(np.isfinite(prem)):
        return no_payload_cells(prem.shape[0])
    ends_g, ends_n = (scale * 1.1 * np.moveaxis(np.maximum(x[:-1], x[1:]), 0, 1) for x in (g_pay, n_pay))
    return PayloadCells(ends_g, ends_n, prem, np.asarray(masses, float))


def posterior_affine(arm: Arm, soil: Soil, parts, cfg: Config, dinv):
    """(gain (n, 3, 3), const (n, 3), soil (n, 2, 3), PayloadCells): the structured M as an
    affine bound in the period's largest commanded |a| per joint, alpha: M(alpha) = const +
    gain @ alpha (A60), the soil part's coefficients of the true and the estimated depth (A63),
    and the payload part of gain and const cell by cell of the true payload (A70).

    The payload and rigid-body parts are linear in a; with the stated box |a| <= accel_bound
    they are maximised over it (``payload_mismatch_bound``, ``state_mismatch_bound``). The
    controller knows the a it commanded over each period, so after the period the largest
    |a_j| is known, and |row_i(X a)| <= sum_j |X|_ij alpha_j with |X| the elementwise max over
    the period's poses (and +- eta_window periods), the payloads and the observer-error
    corners, as the stated parts take it. The other parts (soil, friction, saturation)
    do not depend on a. The same margin and floor. The loop takes min(M, M(alpha)), both sound;
    at alpha = accel_bound M(alpha) >= M (tested), since a max of sums is at most a sum of maxes."""
    q, qd, _, m_nom = parts
    n, ns = cfg.n_steps, cfg.n_sub
    lim = premise_limits(arm, soil, q, m_nom, cfg)
    pe = payload_error_bound(lim["depth_bound"], soil.width, cfg)
    masses = np.linspace(0.0, float(payload_grid(np.asarray(m_nom), cfg)[-1]), N_MASS)
    g_pay, n_pay = (np.asarray(x) for x in _payload_mats(arm, jnp.asarray(q[: n * ns]), jnp.asarray(qd[: n * ns]),
                                                          jnp.asarray(masses)))
    g_pay = np.stack([window_max(g.reshape(n, ns, 3, 3).max(axis=1), cfg.eta_window) for g in g_pay])
    n_pay = np.stack([window_max(g.reshape(n, ns, 3).max(axis=1), cfg.eta_window) for g in n_pay])
    has = np.ones(n)
    if cfg.payload_speed_bound <= 0:  # as payload_mismatch_bound: zero while the plan has no payload nearby
        has = window_max(np.asarray(m_nom)[: n * ns].reshape(n, ns).max(axis=1) > 1.0, cfg.eta_window)
    k = 1 + cfg.eta_margin
    cells = payload_cells(g_pay * has[None, :, None, None], n_pay * has[None, :, None], masses, pe, cfg, k)
    # each cell of true payloads at its own premise (A68), as payload_mismatch_bound
    g_pay, n_pay = 1.1 * cell_max(g_pay, masses, pe, cfg), 1.1 * cell_max(n_pay, masses, pe, cfg)
    g_pay, n_pay = g_pay * has[:, None, None], n_pay * has[:, None]
    e0 = np.deg2rad(np.asarray(cfg.observer_angle_bound_deg, float))
    e1 = np.deg2rad(np.asarray(cfg.observer_rate_bound_deg, float))
    idx = np.arange(0, n * ns, max(ns // 10, 1))
    g_st, n_st = (np.asarray(x) for x in _state_mats(arm, jnp.asarray(q[idx]), jnp.asarray(qd[idx]),
                                                      jnp.asarray(np.asarray(m_nom)[idx]), payload_grid(m_nom, cfg),
                                                      e0, e1))
    g_st = window_max(1.2 * g_st.reshape(n, -1, 3, 3).max(axis=1), cfg.eta_window)
    n_st = window_max(1.2 * n_st.reshape(n, -1, 3).max(axis=1), cfg.eta_window)
    rest = soil_mismatch_bound(arm, soil, q, m_nom, lim["depth_bound"], cfg) + np.einsum(
        "kjl,l->kj", dinv, 2 * np.asarray(arm.coulomb) + np.asarray(arm.viscous) * e1)
    if any(v > 0 for v in cfg.torque_excess_bound):
        rest = rest + np.einsum("kjl,l->kj", dinv, np.asarray(cfg.torque_excess_bound, float))
    gain = k * (g_pay + g_st)
    const = k * (rest + n_pay + n_st) + cfg.eta_floor
    # the soil part per metre of the true and of the estimated depth (A63): it is
    # g (kc_hi h + kc_nom h^) with g the unit-depth row gain over kc_hi + kc_nom
    kc_hi, kc_nom = cfg.kc_range[1], 0.5 * (cfg.kc_range[0] + cfg.kc_range[1])
    unit = soil_mismatch_bound(arm, soil, q, m_nom, np.ones(n), cfg) / (kc_hi + kc_nom)
    soil_coef = k * np.stack([kc_hi * unit, kc_nom * unit], axis=1)  # (n, 2, 3)
    return gain, const, soil_coef, cells


class PeriodBound(NamedTuple):
    """Omega_eta over one period as the estimator uses it: [lo, hi] (3,) and B_d of it (3, M);
    mismatch (3,) the bound on |a - qdd| it rests on, M' (the monitor checks it; A61's rate
    interval uses it). shifted (3,) bool (A71): for these joints eta + s lies in [lo, hi] and
    |a + s - qdd| <= M', s the controller's own soil acceleration at each substep (known), and
    w_support holds B_d of the shift -s as well."""
    lo: jnp.ndarray
    hi: jnp.ndarray
    w_support: jnp.ndarray
    mismatch: jnp.ndarray
    shifted: jnp.ndarray


def input_response_sums(tmpl, b_s, ts: float):
    """(3, 3, M) per joint: int max(n.b, 0), int min(n.b, 0) and int |n.b| over the period, by
    the midpoint rule of ``sets.segment_integral_supports`` (b_s (3, Q, 2)). With lo <= 0 <= hi,
    B_d [lo, hi]'s supports are hi A+ + lo A- + 1e-3 max(|lo|, |hi|) |A| + 1e-15, the same sum."""
    proj = jnp.einsum("jqa,ma->jqm", b_s, tmpl.normals) * (ts / b_s.shape[-2])
    return jnp.stack([jnp.sum(jnp.maximum(proj, 0.0), axis=1), jnp.sum(jnp.minimum(proj, 0.0), axis=1),
                      jnp.sum(jnp.abs(proj), axis=1)], axis=1)


def period_bound(bounds, w_prior, k, alpha, sums, depths=None, payload_range=None) -> PeriodBound:
    """The estimator's Omega_eta for period k once the period has run (A60): M replaced by
    min(M, post_const + post_gain @ alpha), alpha the largest |a| per joint the controller
    commanded over the period, and B_d of it (``input_response_sums``); the a-priori one
    (``w_prior``) where that is not tighter, or the method has no such bound.

    depths (2,) (A63): bounds on the true and on the estimated cut depth over the period
    (``loop.sample_depths``); the soil part then takes them for the envelope's depth where
    they are smaller.

    payload_range (lo, hi) (A70): the payloads [kg] the controller's model used over the period.
    With the true payload m in a cell [m_a, m_b] of ``PayloadCells`` and |dm| within its premise,
    |dm| <= max(m_b - lo, hi - m_a) as well: the payload part takes the smaller premise."""
    cand = candidate(bounds, k, alpha, depths)
    if payload_range is not None:
        cells = bounds.post_payload
        reach = jnp.maximum(cells.masses[1:] - payload_range[0], payload_range[1] - cells.masses[:-1])  # (C,)
        cand = cand - payload_relief(cells, k, alpha, jnp.minimum(cells.prem[k], jnp.maximum(reach, 0.0)))
    return narrowed(bounds, w_prior, k, cand, sums)


def candidate(bounds, k, alpha, depths=None):
    """(3,) period k's M(alpha) = post_const + post_gain @ alpha (A60), less the soil part below
    the envelope's depth where the depths (2,) are given (A63); the payload at its a-priori premise."""
    cand = bounds.post_const[k] + bounds.post_gain[k] @ alpha
    if depths is not None:
        hb = bounds.depth_bound[k]
        short = jnp.where(jnp.isfinite(hb), jnp.maximum(hb - depths, 0.0), 0.0)  # (2,) [m] below the envelope
        cand = cand - short @ bounds.post_soil[k]
    return cand


def payload_relief(cells: PayloadCells, k, alpha, post):
    """(3,) what the payload part of period k's M falls by with each cell's premise post (C,) in
    place of the a-priori one (A70). The part at the a-priori premise is in post_const and
    post_gain, the same products taken in another order (equal to round-off): x (1 - 1e-9)."""
    return (1 - 1e-9) * (payload_part(cells, k, cells.prem[k], alpha) - payload_part(cells, k, post, alpha))


def narrowed(bounds, w_prior, k, cand, sums) -> PeriodBound:
    """Period k's Omega_eta with M replaced by the candidate bound cand (3,) where that is
    tighter (``period_bound``): the a-priori [lo, hi] narrowed by M - cand on each side, and
    B_d of it (``input_response_sums``); the a-priori support ``w_prior`` elsewhere."""
    m = bounds.mismatch_bound[k]
    m_fin = jnp.where(jnp.isfinite(m), m, 0.0)
    tighter = jnp.isfinite(m) & (cand < m_fin)
    d = jnp.where(tighter, m_fin - jnp.where(tighter, cand, m_fin), 0.0)  # no NaN in either branch's gradient
    lo, hi = bounds.eta_lo[k] + d, bounds.eta_hi[k] - d
    w = (hi[:, None] * sums[:, 0] + lo[:, None] * sums[:, 1]
         + 1e-3 * jnp.maximum(-lo, hi)[:, None] * sums[:, 2] + 1e-15)
    return PeriodBound(lo, hi, jnp.where(tighter[:, None], w, w_prior), jnp.where(tighter, cand, m),
                       jnp.zeros(3, bool))


def shifted_bound(bounds, w_prior, k, s_sub, accel, sums, held, normals, depths, payload_range) -> PeriodBound:
    """Period k's Omega_eta with the controller's own soil estimate as a known shift (A71), per
    joint where it is tighter than ``period_bound``'s; that one elsewhere.

    The computed torque adds tl^ = D_h s (D_h the controller's mass matrix at its estimate and
    payload, s = D_h^-1 tl^ known at every substep and held over it). Then, exactly,
    a - qdd = -s + D^-1 (D - D_h)(a + s) - D^-1 (N_h - N) + D^-1 tl + (friction, saturation),
    so m + s has the payload and rigid-body parts at a + s in place of a, the true force's soil
    part, and no part for the estimate's force: M'' = candidate at alpha'' = max |a + s| with the
    estimate's depth at 0 (its coefficient's whole part removed). eta + s then lies in
    [lo, hi] narrowed by M - M'', and w_k in B_d of that plus sum_i held_i (-s_i), the design
    model's exact response to -s held over each substep (``control.held_responses``; 1e-9 of
    max |s| int |n.b| for round-off). s_sub (n, 3), accel (n, 3) the commanded a, held (3, n, 2),
    normals (M, 2) the template's; depths (2,) and payload_range as ``period_bound``'s (A63, A70),
    both needed."""
    base = period_bound(bounds, w_prior, k, jnp.max(jnp.abs(accel), axis=0), sums, depths, payload_range)
    alt = period_bound(bounds, w_prior, k, jnp.max(jnp.abs(accel + s_sub), axis=0), sums,
                       depths.at[1].set(0.0), payload_range)
    use = alt.mismatch < base.mismatch  # alt is tighter than the a-priori M too: base.mismatch <= M
    shift = jnp.einsum("jna,nj->ja", held, -s_sub)  # (3, 2) the response to -s over the period
    w_alt = (alt.w_support + shift @ normals.T
             + 1e-9 * jnp.max(jnp.abs(s_sub), axis=0)[:, None] * sums[:, 2])
    return PeriodBound(jnp.where(use, alt.lo, base.lo), jnp.where(use, alt.hi, base.hi),
                       jnp.where(use[:, None], w_alt, base.w_support), jnp.where(use, alt.mismatch, base.mismatch), use)
