"""Omega_eta, the bound on the design model's disturbance, by the methods of docs/estimator.md.

``METHODS`` maps each ``Config.eta_method`` to its two stages: ``base`` (what does not
depend on the gains: the corner evaluation along the plan, the envelope, the payload
error, |D^-1|) at build time, and ``pad`` (the inner observer's part, from the gains) in
``simulate.with_gains``, differentiable; ``ingredients`` splits Omega_eta into its parts.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import observer as obs_mod
from exjax import soil as soil_mod
from exjax.config import Config
from exjax.corners import controller_soil, eta_bounds, eta_corner_values, eta_envelope_values, window_max  # noqa: F401
from exjax.params import Arm, Soil
from exjax.payload import (_payload_gain, affine_premise, bucket_cap, cell_max, payload_cell_premise,  # noqa: F401
                           payload_error_bound, payload_grid, payload_mismatch_bound)


_tip_path = jax.jit(jax.vmap(kin.tip_position, (None, 0)))  # (S, 2) tip positions along a path
CORNERS = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3, indexing="ij")).reshape(3, -1).T  # (8, 3) sign corners of a box


# The build's bounds compile their pose-by-pose cores with arrays only, never the Config,
# so that configurations that differ elsewhere (a premise, a sample count) share them, in a
# process and in the persistent cache; the period maxima and windows are NumPy on the host.
@jax.jit
def _dinv_poses(arm: Arm, q, grid):
    """(S, 3, 3) the max over the payloads ``grid`` of |D(q_i, m)^-1| at every pose."""
    return jax.vmap(lambda qi: jnp.max(jax.vmap(lambda mm: jnp.abs(jnp.linalg.inv(dyn.mass_matrix(arm, qi, mm))))(grid),
                                       axis=0))(q)


def dinv_bound(arm: Arm, q, m_nom, cfg: Config):
    """(n_steps, 3, 3) elementwise bound of |D^-1| per period along the plan: the max
    over the period and +- eta_window periods, and over payloads from 0 to
    payload_factor x the plan's (rho at its maximum)."""
    n, ns = cfg.n_steps, cfg.n_sub
    vals = np.asarray(_dinv_poses(arm, jnp.asarray(q[: n * ns]), payload_grid(m_nom, cfg)))
    return window_max(vals.reshape(n, ns, 3, 3).max(axis=1), cfg.eta_window)


def derived_eta_parts(model, cfg: Config, kp, kv):
    """(M, P), each (n_steps, 3): the mismatch bound and the observer part of Omega_eta
    by the derived method, so that |eta| <= M + P.

    eta = m + Kp eps0 + Kv eps1 (``exjax.observer``). The bound M on the mismatch m is
    the corner + envelope evaluation of the base bound plus what the observer's rate
    error does through the friction the controller compensates at the estimated rate:
    |D^-1| (2 b_c + b_v E1), E1 the bound on |eps1|, which depends on M
    in turn: the fixed point of that small loop (gain rho < 1) is computed by iteration
    and its remainder bounded by rho^k / (1 - rho). The observer part is the l1 bound
    of its error dynamics driven by M and the angle noise, from the first substep on.
    """
    resp, ns, dt = model.bounds.obs_resp, cfg.n_sub, cfg.ts / cfg.n_sub
    base = jnp.maximum(-model.bounds.eta_lo_base, model.bounds.eta_hi_base)  # (n, 3)
    arm, zero, one = model.arm_nom, jnp.zeros(3), jnp.ones(3)

    def per_period(x_sub):
        return x_sub.reshape(-1, ns, 3).max(axis=1)

    def e1_bound(m_per):
        m_sub = jnp.repeat(m_per, ns, axis=0)
        return per_period(obs_mod.observer_pad(resp, zero, one, m_sub, model.ctrl.noise, model.bounds.eps0, dt))

    def friction_term(e1):  # |tanh(a) - tanh(b)| <= 2: the Coulomb part, affine in E1
        return jnp.einsum("kjl,kl->kj", model.bounds.dinv_abs, 2 * arm.coulomb + arm.viscous * e1)

    rho = contraction_factor(model, cfg)
    m = m0 = base + friction_term(e1_bound(base))
    for _ in range(3):
        m = base + friction_term(e1_bound(m))
    # remainder of the fixed-point iteration; no bound at all unless it contracts (then inf:
    # every check of eta fails and the verdict says so)
    m = jnp.where(rho < 1, m + rho**3 / (1 - rho) * jnp.max(m0 - base), jnp.inf)
    pad_sub = obs_mod.observer_pad(resp, kp, kv, jnp.repeat(m, ns, axis=0), model.ctrl.noise, model.bounds.eps0, dt)
    return m, per_period(pad_sub)


def premise_limits(arm: Arm, soil: Soil, q, m_nom, cfg: Config):
    """What the envelope and the |D^-1| grid assume about the run, for the loop to check at
    every substep: the cut depth per period (the plan's deepest within +- eta_window periods
    plus eta_depth_margin; inf where no envelope is used) and the heaviest payload the
    |D^-1| bound covers (payload_factor x the plan's heaviest at rho's maximum; inf where
    not used)."""
    n, ns = cfg.n_steps, cfg.n_sub
    inf = dict(depth_bound=np.full(n, np.inf), payload_cap=np.asarray(np.inf))
    if cfg.eta_method not in ("envelope", "derived", "structured"):
        return inf
    tip_z = np.asarray(_tip_path(arm, jnp.asarray(q[: n * ns])))[:, 1]
    h = np.asarray(soil_mod.smooth_relu(np.asarray(soil.ground_z) - tip_z + cfg.eta_depth_margin,
                                        np.asarray(soil.depth_smoothing)))
    out = dict(depth_bound=window_max(h.reshape(n, ns).max(axis=1), cfg.eta_window), payload_cap=inf["payload_cap"])
    if cfg.eta_method in ("derived", "structured"):
        out["payload_cap"] = np.asarray(float(payload_grid(np.asarray(m_nom), cfg)[-1]))
    return out


def contraction_factor(model, cfg: Config):
    """rho of the derived method's friction fixed point (must be < 1 for the bound to exist)."""
    _, g_m1 = obs_mod.l1_gains(model.bounds.obs_resp, jnp.zeros(3), jnp.ones(3), cfg.ts / cfg.n_sub)
    return jnp.max(jnp.einsum("kjl,l->kj", model.bounds.dinv_abs, model.arm_nom.viscous * g_m1))


def soil_row_bound(arm: Arm, soil: Soil, q, payloads, kc_hi, kc_nom, depth):
    """(3,) the soil part's bound at one pose: max over the payloads of the row norms of
    D^-1 J^T, times (kc_hi + kc_nom) b sqrt(1 + psi^2) depth (``soil_mismatch_bound``)."""
    jt = kin.tip_jacobian(arm, q).T
    g = jnp.max(jax.vmap(lambda mm: jnp.linalg.norm(jnp.linalg.solve(dyn.mass_matrix(arm, q, mm), jt), axis=1)
                         )(payloads), axis=0)
    return g * (kc_hi + kc_nom) * soil.width * jnp.sqrt(1 + soil.psi**2) * depth


def soil_mismatch_bound(arm: Arm, soil: Soil, q, m_nom, depth_bound, cfg: Config):
    """(n_steps, 3) bound on the soil torque's part of a - qdd, D^-1 (tau_L - tau_L^).

    Both forces act at the teeth: the plant's, k_c b h |d| sqrt(1 + psi^2) with |d| <= 1
    whatever the tip velocity's direction, and the controller's estimate, the same with
    nominal k_c at the estimated state, both with h at most the envelope's depth (a
    premise the loop checks for the true and the estimated state at every substep). The
    difference of two forces of these sizes, in any directions, moves joint i by at most
    |row_i(D^-1 J^T)| (|F| + |F^|): exact in k_c (affine), attained when the estimated
    velocity's direction is opposite the true one (a reversal; tested). The row norm is
    maximised over the payload grid of ``dinv_bound`` along the plan, then over the period
    and +- eta_window periods."""
    n, ns, grid = cfg.n_steps, cfg.n_sub, payload_grid(m_nom, cfg)
    kc_nom = 0.5 * (cfg.kc_range[0] + cfg.kc_range[1])
    unit = np.asarray(_soil_poses(arm, soil, jnp.asarray(q[: n * ns]), grid, cfg.kc_range[1], kc_nom))
    g = window_max(unit.reshape(n, ns, 3).max(axis=1), cfg.eta_window)
    return g * np.asarray(depth_bound)[:, None]


@jax.jit
def _soil_poses(arm: Arm, soil: Soil, q, grid, kc_hi, kc_nom):
    """(S, 3) ``soil_row_bound`` at unit depth at every pose."""
    return jax.vmap(lambda qi: soil_row_bound(arm, soil, qi, grid, kc_hi, kc_nom, 1.0))(q)


def state_mismatch_bound(arm: Arm, q, qd, m_nom, cfg: Config):
    """(n_steps, 3) bound on the rigid-body part of a - qdd from the controller's state
    error, D^-1 ((D(q) - D(th)) a + CG(q, qd) - CG(th, thd)) (CG: Coriolis and gravity),
    with |th - q|, |thd - qd| inside the stated observer-error bounds (checked at every
    substep) and |a| <= accel_bound: the largest |row_j| of that vector over the corners of
    those boxes and over ``payload_grid`` for D^-1 (a grid, not a proof; |a - qdd| <= M is
    checked), at every 10th substep of the plan, times 1.2, then over the period and
    +- eta_window periods (A53)."""
    n, ns = cfg.n_steps, cfg.n_sub
    e0 = np.deg2rad(np.asarray(cfg.observer_angle_bound_deg, float))
    e1 = np.deg2rad(np.asarray(cfg.observer_rate_bound_deg, float))
    idx, grid = np.arange(0, n * ns, max(ns // 10, 1)), payload_grid(m_nom, cfg)
    acc = np.asarray(_state_poses(arm, jnp.asarray(q[idx]), jnp.asarray(qd[idx]), jnp.asarray(np.asarray(m_nom)[idx]),
                                  grid, e0, e1, np.asarray(cfg.accel_bound, float))) * 1.2  # (len(idx), 3) [rad/s^2]
    per = acc.reshape(n, -1, 3).max(axis=1)
    return window_max(per, cfg.eta_window)


@jax.jit
def _state_poses(arm: Arm, q, qd, m, grid, e0, e1, a_max):
    """(S, 3) at every pose, the largest |row_j| of D^-1 times the rigid-body torque
    difference over the 512 corners of the observer-error and |a| boxes and the payloads."""
    signs = jnp.asarray(CORNERS)
    a_c = signs * a_max

    def at(qi, qdi, mi):
        def diff(s0, s1, a):
            qh, qdh = qi + s0 * e0, qdi + s1 * e1
            return (dyn.mass_matrix(arm, qi, mi) @ a - dyn.mass_matrix(arm, qh, mi) @ a
                    + dyn.coriolis_gravity(arm, qi, qdi, mi) - dyn.coriolis_gravity(arm, qh, qdh, mi))

        f = jax.vmap(jax.vmap(jax.vmap(diff, (None, None, 0)), (None, 0, None)), (0, None, None))
        tau = f(signs, signs, a_c).reshape(-1, 3)  # (512, 3) [N m]
        d_inv = jax.vmap(lambda mm: jnp.linalg.inv(dyn.mass_matrix(arm, qi, mm)))(grid)  # (5, 3, 3)
        return jnp.max(jnp.abs(jnp.einsum("gjl,cl->gcj", d_inv, tau)), axis=(0, 1))

    return jax.vmap(at)(q, qd, m)


def structured_parts(arm: Arm, soil: Soil, parts, cfg: Config):
    """The structured method's parts of M per period (docs/estimator.md, A39), name -> (n, 3)
    [rad/s^2], and the |D^-1| bound: soil (any direction, the envelope's depth), payload
    error (structured), friction and rigid-body terms at the stated observer error, and
    with a stated torque excess, the saturation's |D^-1| times it (A49)."""
    q, qd, _, m_nom = parts
    lim = premise_limits(arm, soil, q, m_nom, cfg)
    dinv = dinv_bound(arm, q, m_nom, cfg)
    e1 = np.deg2rad(np.asarray(cfg.observer_rate_bound_deg))
    out = dict(
        soil=soil_mismatch_bound(arm, soil, q, m_nom, lim["depth_bound"], cfg),
        payload=payload_mismatch_bound(arm, q, qd, m_nom, payload_error_bound(lim["depth_bound"], soil.width, cfg), cfg,
                                       True),
        friction=np.einsum("kjl,l->kj", dinv, 2 * np.asarray(arm.coulomb) + np.asarray(arm.viscous) * e1),
        state=state_mismatch_bound(arm, q, qd, m_nom, cfg))
    if any(v > 0 for v in cfg.torque_excess_bound):  # saturation: D^-1 (command - delivered), A49
        out["saturation"] = np.einsum("kjl,l->kj", dinv, np.asarray(cfg.torque_excess_bound, float))
    return out, dinv


def _base_structured(arm, soil, parts, cfg):
    """M = the sum of ``structured_parts``, inflated by eta_margin plus eta_floor; the
    gain-dependent observer part comes in ``_pad_structured``."""
    p, dinv = structured_parts(arm, soil, parts, cfg)
    m = sum(p.values()) * (1 + cfg.eta_margin) + cfg.eta_floor
    return -m, m, dinv


def _pad_structured(model, cfg, kp, kv):
    """The observer part of eta: the smaller of its derived l1 bound (driven by M and the
    noise) and Kp E0 + Kv E1 with the stated observer-error bounds (checked at every
    substep); both hold under their premises."""
    m = model.bounds.eta_hi_base
    resp, ns, dt = model.bounds.obs_resp, cfg.n_sub, cfg.ts / cfg.n_sub
    derived = obs_mod.observer_pad(resp, kp, kv, jnp.repeat(m, ns, axis=0), model.ctrl.noise, model.bounds.eps0, dt)
    derived = derived.reshape(-1, ns, 3).max(axis=1)
    stated = kp * jnp.deg2rad(jnp.asarray(cfg.observer_angle_bound_deg)) \
        + kv * jnp.deg2rad(jnp.asarray(cfg.observer_rate_bound_deg))
    return m, jnp.minimum(derived, stated)


# ---------------------------------------------------------------- the methods, as a table
def _base_corner(arm, soil, parts, cfg):
    lo, hi = eta_bounds(jax.jit(eta_corner_values, static_argnums=3)(arm, soil, parts, cfg), cfg)
    return lo, hi, np.zeros((cfg.n_steps, 3, 3))


def _base_envelope(arm, soil, parts, cfg):
    corner = jax.jit(eta_corner_values, static_argnums=3)(arm, soil, parts, cfg)
    envelope = jax.jit(eta_envelope_values, static_argnums=3)(arm, soil, parts, cfg)
    lo, hi = eta_bounds(corner, cfg, envelope)
    return lo, hi, np.zeros((cfg.n_steps, 3, 3))


def _base_derived(arm, soil, parts, cfg):
    q, qd, _, m_nom = parts
    lo, hi, _ = _base_envelope(arm, soil, parts, cfg)
    dinv = dinv_bound(arm, q, m_nom, cfg)
    pe = payload_error_bound(premise_limits(arm, soil, q, m_nom, cfg)["depth_bound"], soil.width, cfg)
    pay = payload_mismatch_bound(arm, q, qd, m_nom, pe, cfg)
    return lo - pay, hi + pay, dinv


def _pad_stated(model, cfg, kp, kv):
    """Single-rate: none; two-rate: what the inner observer's error can command, stated as
    Kp * noise + Kv * observer_vel_bound."""
    base = jnp.maximum(-model.bounds.eta_lo_base, model.bounds.eta_hi_base)
    if cfg.structure != "two_rate":
        return base, jnp.zeros(3)
    return base, kp * model.ctrl.noise + kv * cfg.observer_vel_bound


def _pad_derived(model, cfg, kp, kv):
    mis, obs_pad = derived_eta_parts(model, cfg, kp, kv)
    return mis, obs_pad + mis - jnp.maximum(-model.bounds.eta_lo_base, model.bounds.eta_hi_base)


class Method(NamedTuple):
    """base(arm, soil, (q, qd, qdd, m_nom), cfg) -> (lo, hi, |D^-1| bound), NumPy, at build;
    pad(model, cfg, kp, kv) -> (mismatch bound M, inflation of [lo, hi]), JAX, per gains."""

    base: Callable
    pad: Callable


METHODS = {
    "corner": Method(_base_corner, _pad_stated),
    "envelope": Method(_base_envelope, _pad_stated),
    "derived": Method(_base_derived, _pad_derived),
    "structured": Method(_base_structured, _pad_structured),
}


def ingredients(model, cfg: Config):
    """Omega_eta's half-width per period split into its parts, name -> (n_steps, 3)
    [rad/s^2], for the structured and the derived methods (docs/estimator.md); the parts add
    up to the half-width (``total``). Matched realised quantities (``simulate.rollout``
    with diagnostics): soil <-> m_soil_peak, friction <-> m_fric_peak, payload + state <->
    m_rest_peak, mismatch (the sum M) <-> mismatch_peak, observer <-> observer_peak."""
    arm, soil = model.arm_nom, model.soil
    q, qd, m_nom = (np.asarray(a) for a in (model.ref.q, model.ref.qd, model.ref.payload))
    hw = np.maximum(-np.asarray(model.bounds.eta_lo), np.asarray(model.bounds.eta_hi))
    mis = np.asarray(model.bounds.mismatch_bound)
    if cfg.eta_method == "structured":
        parts, _ = structured_parts(arm, soil, (q, qd, None, m_nom), cfg)
        parts["margin"] = mis - sum(parts.values())
    elif cfg.eta_method == "derived":
        pe = np.asarray(model.bounds.payload_error)
        pay = payload_mismatch_bound(arm, q, qd, m_nom, pe, cfg)
        base = np.maximum(-np.asarray(model.bounds.eta_lo_base), np.asarray(model.bounds.eta_hi_base))
        parts = dict(corner_envelope_margin=base - pay, payload=pay, friction=mis - base)
    else:
        raise ValueError(f"ingredients are split for the structured and derived methods, not {cfg.eta_method!r}")
    parts["observer"] = hw - mis
    parts["total"] = hw
    return parts
