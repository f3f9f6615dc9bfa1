"""Omega_eta, the bound on the design model's disturbance, by the methods of docs/estimator.md.

``METHODS`` maps each ``Config.eta_method`` to its two stages: ``base`` (what does not
depend on the gains: the corner evaluation along the plan, the envelope, the payload
error, |D^-1|) at build time, and ``pad`` (what the gains add: the inner observer's part)
in ``simulate.with_gains``, differentiable for tuning. ``ingredients`` splits a built
model's Omega_eta into its parts for the report.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exjax import control as ctl
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import observer as obs_mod
from exjax import soil as soil_mod
from exjax.config import Config
from exjax.params import Arm, Soil, replace


def window_max(x, w: int):
    """Max over the +- w neighbours along axis 0 (booleans: any), as the input's array type."""
    xp = jnp if isinstance(x, jax.Array) else np
    n = x.shape[0]
    return xp.stack([x[max(0, k - w): k + w + 1].max(0) for k in range(n)])


def controller_soil(soil: Soil, cfg: Config) -> Soil:
    """The controller's soil model: the plant's, with its own force-fade speed."""
    return replace(soil, speed_eps=jnp.asarray(cfg.comp_speed_eps))


def eta_corner_values(arm: Arm, soil: Soil, model_parts, cfg: Config):
    """eta = a - qdd along the desired path at the corners of the (k_c, rho_s) box.

    The first step of the Omega_eta method (docs/estimator.md): the plant at the
    desired state with the parameter corners, the controller at the desired state with
    nominal parameters. Single-rate holds the period's first torque over the period
    (the variation of the loop within one sample); two-rate recomputes it each substep.
    Returns (n_steps, n_sub, 4, 3).
    """
    q, qd, qdd, m_nom = model_parts
    two_rate = cfg.structure == "two_rate"
    kc_nom, rho_nom = jnp.mean(soil.kc_range), jnp.mean(soil.rho_range)
    n, ns = cfg.n_steps, cfg.n_sub

    def torque(i):
        return ctl.computed_torque(arm, controller_soil(soil, cfg), kc_nom, q[i], qd[i], qdd[i], m_nom[i])

    def eta_at(i_sub, i_ctrl, kc, rho):
        i_u = i_sub if two_rate else i_ctrl
        u = torque(i_u)
        ms = m_nom[i_sub] * rho / rho_nom
        tl = soil_mod.load_torque(arm, soil, q[i_sub], qd[i_sub], kc)
        acc = dyn.forward_dynamics(arm, q[i_sub], qd[i_sub], u, tl, ms)
        return qdd[i_u] - acc

    i_sub = jnp.arange(n * ns).reshape(n, ns)
    i_ctrl = jnp.broadcast_to(jnp.arange(n)[:, None] * ns, (n, ns))
    corners = jnp.array([[k, r] for k in cfg.kc_range for r in cfg.rho_range])
    f = jax.vmap(eta_at, (0, 0, None, None))
    vals = jax.vmap(lambda c: f(i_sub.ravel(), i_ctrl.ravel(), c[0], c[1]))(corners)  # (4, n*ns, 3)
    return jnp.moveaxis(vals.reshape(4, n, ns, 3), 0, 2)


def eta_envelope_values(arm: Arm, soil: Soil, model_parts, cfg: Config):
    """(n_steps, n_sub, 3) worst-case soil-torque mismatch through D^-1 along the path.

    The controller's soil estimate is made at the *estimated* state, so its force
    direction can be wrong (near-zero tip speed, observer error): the mismatch
    tau_L - tau_L^ is bounded per joint by |r_i| |F| + |r_i| |F^|, r_i the lever from
    joint i to the teeth and |F| = k_c b h sqrt(1 + psi^2) (k_c at its maximum for the
    plant, nominal for the controller), with the cut depth of the plan deepened by
    eta_depth_margin. Mapped to accelerations by |D^-1| (heaviest payload).
    """
    q, _, _, m_nom = model_parts
    kc_hi, kc_nom = cfg.kc_range[1], 0.5 * (cfg.kc_range[0] + cfg.kc_range[1])
    m_max = m_nom * cfg.rho_range[1] / (0.5 * (cfg.rho_range[0] + cfg.rho_range[1]))

    def env(qi, mi):
        p = kin.joint_positions(arm, qi)
        lever = jnp.linalg.norm(p[-1] - p[:3], axis=-1)
        h = soil_mod.smooth_relu(soil.ground_z - p[-1, 1] + cfg.eta_depth_margin, soil.depth_smoothing)
        force = (kc_hi + kc_nom) * soil.width * h * jnp.sqrt(1 + soil.psi**2)
        d_inv = jnp.linalg.inv(dyn.mass_matrix(arm, qi, mi))
        return jnp.abs(d_inv) @ (lever * force)

    n, ns = cfg.n_steps, cfg.n_sub
    return jax.vmap(env)(q[: n * ns], m_max[: n * ns]).reshape(n, ns, 3)


def dinv_bound(arm: Arm, q, m_nom, cfg: Config):
    """(n_steps, 3, 3) elementwise bound of |D^-1| per period along the plan: the max
    over the period and +- eta_window periods, and over payloads from 0 to
    payload_factor x the plan's (rho at its maximum)."""
    n, ns = cfg.n_steps, cfg.n_sub
    m_max = jnp.max(m_nom) * cfg.rho_range[1] / (0.5 * (cfg.rho_range[0] + cfg.rho_range[1])) * cfg.payload_factor
    grid = jnp.linspace(0.0, 1.0, 5) * m_max
    vals = jax.vmap(lambda qi: jnp.max(jax.vmap(lambda mm: jnp.abs(jnp.linalg.inv(dyn.mass_matrix(arm, qi, mm))))(grid),
                                       axis=0))(q[: n * ns])
    return window_max(vals.reshape(n, ns, 3, 3).max(axis=1), cfg.eta_window)


def payload_mismatch_bound(arm: Arm, q, qd, m_nom, cfg: Config):
    """(n_steps, 3) what a payload error does to a - qdd, along the plan.

    With the true payload m = m^ + dm, D = D^ + dm P and N = N^ + dm n_1 (P, n_1 the
    payload's inertia and bias per kg at the bucket COM): a - qdd = dm D(m)^-1 (P a + n_1),
    bounded by |dm| |D(m)^-1| (|P| accel_bound + |n_1|), maximised over dm on a grid of
    [-m^, payload_error] (the effect saturates: a large payload error moves the arm
    little more than the payload itself), inflated by 10 % for the grid, and maximised
    over the period and +- eta_window periods. Zero while the plan has no payload yet
    within the window (nothing can be in the bucket before the teeth reach the ground).
    """
    n, ns = cfg.n_steps, cfg.n_sub
    a_max = jnp.asarray(cfg.accel_bound)
    frac = jnp.linspace(0.0, 1.0, 9)

    def at(qi, qdi, mi):
        p = dyn.mass_matrix(arm, qi, 1.0) - dyn.mass_matrix(arm, qi, 0.0)
        b = dyn.bias_forces(arm, qi, qdi, 1.0) - dyn.bias_forces(arm, qi, qdi, 0.0)
        v = jnp.abs(p) @ a_max + jnp.abs(b)
        dms = jnp.concatenate([-mi * frac, cfg.payload_error * frac])

        def one(dm):
            return jnp.abs(dm) * jnp.abs(jnp.linalg.inv(dyn.mass_matrix(arm, qi, mi + dm))) @ v

        return jnp.max(jax.vmap(one)(dms), axis=0)

    v = jax.vmap(at)(q[: n * ns], qd[: n * ns], m_nom[: n * ns]).reshape(n, ns, 3).max(axis=1) * 1.1
    has = m_nom[: n * ns].reshape(n, ns).max(axis=1) > 1.0  # [kg]: the softplus depth is never exactly 0
    v, has = window_max(v, cfg.eta_window), window_max(has, cfg.eta_window)
    return jnp.where(has[:, None], v, 0.0)


def eta_bounds(corner_vals, cfg: Config, envelope=None):
    """Omega_eta per period and joint, (n_steps, 3) lo and hi [rad/s^2] (docs/estimator.md).

    [min, max] of the corner values over the period and +- eta_window periods around it
    (so a lag of the real dig behind the plan stays covered), widened to contain 0,
    then inflated by eta_margin * max(|lo|, |hi|) + eta_floor. The gain-dependent part
    (two-rate) is added by ``with_gains``.
    """
    v = np.asarray(corner_vals)
    lo = v.min(axis=(1, 2))
    hi = v.max(axis=(1, 2))
    w = cfg.eta_window
    lo_w, hi_w = -window_max(-lo, w), window_max(hi, w)
    lo_w, hi_w = np.minimum(lo_w, 0.0), np.maximum(hi_w, 0.0)
    if envelope is not None:
        e_w = window_max(np.asarray(envelope).max(axis=1), w)
        lo_w, hi_w = lo_w - e_w, hi_w + e_w
    pad = cfg.eta_margin * np.maximum(-lo_w, hi_w) + cfg.eta_floor
    return lo_w - pad, hi_w + pad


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
    resp, ns, dt = model.obs_resp, cfg.n_sub, cfg.ts / cfg.n_sub
    base = jnp.maximum(-model.eta_lo_base, model.eta_hi_base)  # (n, 3)
    arm = model.arm_nom
    zero, one = jnp.zeros(3), jnp.ones(3)

    def per_period(x_sub):
        return x_sub.reshape(-1, ns, 3).max(axis=1)

    def e1_bound(m_per):
        m_sub = jnp.repeat(m_per, ns, axis=0)
        return per_period(obs_mod.observer_pad(resp, zero, one, m_sub, model.noise, model.eps0, dt))

    def friction_term(e1):  # |tanh(a) - tanh(b)| <= 2: the Coulomb part, affine in E1
        return jnp.einsum("kjl,kl->kj", model.dinv_abs, 2 * arm.coulomb + arm.viscous * e1)

    rho = contraction_factor(model, cfg, kp, kv)
    m0 = base + friction_term(e1_bound(base))
    m = m0
    for _ in range(3):
        m = base + friction_term(e1_bound(m))
    # remainder of the fixed-point iteration; no bound at all unless it contracts (then inf:
    # every check of eta fails and the verdict says so)
    m = jnp.where(rho < 1, m + rho**3 / (1 - rho) * jnp.max(m0 - base), jnp.inf)
    pad_sub = obs_mod.observer_pad(resp, kp, kv, jnp.repeat(m, ns, axis=0), model.noise, model.eps0, dt)
    return m, per_period(pad_sub)


def premise_limits(arm: Arm, soil: Soil, q, m_nom, cfg: Config):
    """What the envelope and the |D^-1| grid assume about the run, for the loop to check at
    every substep: the cut depth per period (the plan's deepest within +- eta_window periods
    plus eta_depth_margin; inf where no envelope is used) and the heaviest payload the
    |D^-1| bound covers (payload_factor x the plan's heaviest at rho's maximum; inf where
    not used)."""
    n, ns = cfg.n_steps, cfg.n_sub
    inf = dict(depth_bound=np.full(n, np.inf), payload_cap=np.asarray(np.inf))
    if cfg.eta_method not in ("envelope", "derived"):
        return inf
    tip_z = np.asarray(jax.jit(jax.vmap(kin.tip_position, (None, 0)))(arm, jnp.asarray(q[: n * ns])))[:, 1]
    h = np.asarray(soil_mod.smooth_relu(np.asarray(soil.ground_z) - tip_z + cfg.eta_depth_margin,
                                        np.asarray(soil.depth_smoothing)))
    out = dict(depth_bound=window_max(h.reshape(n, ns).max(axis=1), cfg.eta_window), payload_cap=inf["payload_cap"])
    if cfg.eta_method == "derived":
        rho_nom = 0.5 * (cfg.rho_range[0] + cfg.rho_range[1])
        out["payload_cap"] = np.asarray(float(np.max(m_nom)) * cfg.rho_range[1] / rho_nom * cfg.payload_factor)
    return out


def contraction_factor(model, cfg: Config, kp, kv):
    """rho of the derived method's friction fixed point (must be < 1 for the bound to exist)."""
    _, g_m1 = obs_mod.l1_gains(model.obs_resp, jnp.zeros(3), jnp.ones(3), cfg.ts / cfg.n_sub)
    return jnp.max(jnp.einsum("kjl,l->kj", model.dinv_abs, model.arm_nom.viscous * g_m1))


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
    dinv = jax.jit(dinv_bound, static_argnums=3)(arm, q, m_nom, cfg)
    pay = np.asarray(jax.jit(payload_mismatch_bound, static_argnums=4)(arm, q, qd, m_nom, cfg))
    return lo - pay, hi + pay, dinv


def _pad_stated(model, cfg, kp, kv):
    """Single-rate: none; two-rate: what the inner observer's error can command, stated as
    Kp * noise + Kv * observer_vel_bound."""
    base = jnp.maximum(-model.eta_lo_base, model.eta_hi_base)
    if cfg.structure != "two_rate":
        return base, jnp.zeros(3)
    return base, kp * model.noise + kv * cfg.observer_vel_bound


def _pad_derived(model, cfg, kp, kv):
    mis, obs_pad = derived_eta_parts(model, cfg, kp, kv)
    return mis, obs_pad + mis - jnp.maximum(-model.eta_lo_base, model.eta_hi_base)


class Method(NamedTuple):
    """base(arm, soil, (q, qd, qdd, m_nom), cfg) -> (lo, hi, |D^-1| bound), NumPy, at build;
    pad(model, cfg, kp, kv) -> (mismatch bound M, inflation of [lo, hi]), JAX, per gains."""

    base: Callable
    pad: Callable


METHODS = {
    "corner": Method(_base_corner, _pad_stated),
    "envelope": Method(_base_envelope, _pad_stated),
    "derived": Method(_base_derived, _pad_derived),
}
