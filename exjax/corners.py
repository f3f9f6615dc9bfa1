"""Evaluation along the plan for Omega_eta (``exjax.disturbance``): the sliding-window
maximum every method uses, the controller's soil model, and the stated methods' corner and
envelope evaluations (the paper's Omega_eta read literally, and its first repair)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from exjax import control as ctl
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import soil as soil_mod
from exjax.config import Config
from exjax.params import Arm, Soil, replace


def window_max(x, w: int):
    """Max over the +- w neighbours along axis 0 (booleans: any), as the input's array type."""
    xp = jnp if isinstance(x, jax.Array) else np
    return xp.stack([x[max(0, k - w): k + w + 1].max(0) for k in range(x.shape[0])])


def controller_soil(soil: Soil, cfg: Config) -> Soil:
    """The controller's soil model: the plant's, with its own force-fade speed."""
    return replace(soil, speed_eps=jnp.asarray(cfg.comp_speed_eps))


def eta_corner_values(arm: Arm, soil: Soil, model_parts, cfg: Config):
    """eta = a - qdd along the desired path at the corners of the (k_c, rho_s) box.

    The first step of the Omega_eta method (docs/estimator.md): the plant at the
    desired state with the parameter corners, the controller at the desired state with
    nominal parameters. Single-rate holds the period's first torque over the period
    (the variation of the loop within one sample); two-rate recomputes it each substep.
    Returns (n_steps, n_sub, 4, 3)."""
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


def eta_bounds(corner_vals, cfg: Config, envelope=None):
    """Omega_eta per period and joint, (n_steps, 3) lo and hi [rad/s^2] (docs/estimator.md).

    [min, max] of the corner values over the period and +- eta_window periods around it
    (so a lag of the real dig behind the plan stays covered), widened to contain 0,
    then inflated by eta_margin * max(|lo|, |hi|) + eta_floor. The gain-dependent part
    (two-rate) is added by ``with_gains``.
    """
    v = np.asarray(corner_vals)
    lo, hi = v.min(axis=(1, 2)), v.max(axis=(1, 2))
    w = cfg.eta_window
    lo_w, hi_w = np.minimum(-window_max(-lo, w), 0.0), np.maximum(window_max(hi, w), 0.0)
    if envelope is not None:
        e_w = window_max(np.asarray(envelope).max(axis=1), w)
        lo_w, hi_w = lo_w - e_w, hi_w + e_w
    pad = cfg.eta_margin * np.maximum(-lo_w, hi_w) + cfg.eta_floor
    return lo_w - pad, hi_w + pad
