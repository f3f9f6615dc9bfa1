"""The closed loop: plant (RK4 substeps), measurement, information set, delta_a, torque.

``build_model(config)`` makes the traced model once (IK, Omega_eta, templates);
``rollout(model, sample, spec)`` runs one dig as a fixed-length ``lax.scan`` and
returns per-control-step arrays; it ``vmap``s over samples unchanged.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exjax import control as ctl
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import rfunctions as rf
from exjax import sets
from exjax import soil as soil_mod
from exjax import trajectory as traj
from exjax.config import Config
from exjax.params import Arm, Soil, default_arm, default_soil, pytree_dataclass, replace


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """Static part of a rollout: anything that changes the program (recompiles)."""

    controller: str = "paper"
    two_rate: bool = False
    n_steps: int = 100
    n_sub: int = 10
    ts: float = 0.1
    containment_tol: float = 1e-9  # [rad] of the R-function: round-off allowance only
    remat: bool = False  # recompute each period's substeps in the backward pass (tuning)


@pytree_dataclass
class Model:
    """Traced static model of one study (arrays only)."""

    arm_nom: Arm
    soil: Soil
    gains: ctl.Gains
    noise: jnp.ndarray  # (3,) half-width of the angle noise [rad]
    kc_nom: jnp.ndarray
    rho_nom: jnp.ndarray
    knots_x: jnp.ndarray  # (K,)
    ref_q: jnp.ndarray  # (n_steps*n_sub + 1, 3) desired angles on the substep grid
    ref_qd: jnp.ndarray
    ref_qdd: jnp.ndarray
    payload_nom: jnp.ndarray  # (n_steps*n_sub + 1,) controller's payload estimate [kg]
    d_shift: jnp.ndarray  # (n_steps, 3, 2) known desired-path term of the single-rate model
    phi: jnp.ndarray  # (3, 2, 2) design-model state matrix per joint
    gam: jnp.ndarray  # (3, 2) design-model input vector per joint
    eta_lo: jnp.ndarray  # (n_steps, 3) Omega_eta per period [rad/s^2]
    eta_hi: jnp.ndarray
    eta_lo_base: jnp.ndarray  # (n_steps, 3) the same before the gain-dependent inflation
    eta_hi_base: jnp.ndarray
    w_support: jnp.ndarray  # (n_steps, 3, M) supports of B_d Omega_eta
    init_support: jnp.ndarray  # (3, M) initial information set
    normals: jnp.ndarray  # (M, 2) template
    vertex_maps: jnp.ndarray  # (M, 2, 2)
    pd_kp: jnp.ndarray  # (3,) torque gains of the PD baseline [N m/rad]
    pd_kd: jnp.ndarray
    obs_alpha: jnp.ndarray
    obs_beta: jnp.ndarray
    torque_limit: jnp.ndarray  # (3,)
    da_limit: jnp.ndarray  # ()


@pytree_dataclass
class Sample:
    """One realisation of the uncertainty."""

    arm: Arm  # the true arm (model mismatch when it differs from arm_nom)
    kc: jnp.ndarray  # (K,) k_c at the knots along the cut [N/m^2]
    rho: jnp.ndarray  # (K,) rho_s at the knots [kg/m^3]
    key: jnp.ndarray  # PRNG key of the measurement noise
    x0: jnp.ndarray  # (3, 2) initial tracking error (e, e_dot)


def spec_of(cfg: Config) -> LoopSpec:
    return LoopSpec(controller=cfg.controller, two_rate=cfg.structure == "two_rate",
                    n_steps=cfg.n_steps, n_sub=cfg.n_sub, ts=cfg.ts)


def arms_of(cfg: Config):
    base = default_arm(com_fraction=cfg.com_fraction, inertia_about=cfg.inertia_about)
    return replace(base, viscous=base.viscous * cfg.friction_scale, coulomb=base.coulomb * cfg.friction_scale)


def soil_of(cfg: Config) -> Soil:
    s = default_soil(width=cfg.width, psi=cfg.psi)
    return replace(s, ground_z=jnp.asarray(cfg.ground_z), kc_range=jnp.asarray(cfg.kc_range),
                   rho_range=jnp.asarray(cfg.rho_range))


def _template(cfg: Config):
    return sets.make_template(cfg.n_dirs, cfg.ts)


def reference(cfg: Config, arm: Arm):
    """Desired joint trajectory resampled on the plant substep grid."""
    path = traj.DigPath()
    gamma = traj.mode_gamma(arm, path, cfg.mode, cfg.ik_lambda)
    ref = traj.solve_ik(arm, path, gamma, cfg.ik_lambda, dt=1e-3)
    dt_sub = cfg.ts / cfg.n_sub
    stride = dt_sub / 1e-3
    if abs(stride - round(stride)) > 1e-9 or round(stride) < 1:
        raise ValueError("the substep Ts/n_sub must be a whole number of milliseconds")
    idx = np.arange(cfg.n_steps * cfg.n_sub + 1) * int(round(stride))
    return ref, idx, gamma


def nominal_payload(arm: Arm, soil: Soil, rho, q, qd, dt):
    """Payload the controller expects along the desired path (nominal rho, trapezoid rule)."""
    def rate(q, qd):
        tip = kin.tip_position(arm, q)
        return soil_mod.payload_rate(soil, tip, kin.tip_jacobian(arm, q) @ qd, rho)

    r = jax.vmap(rate)(q, qd)
    return jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (r[1:] + r[:-1]) * dt)])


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
        return ctl.computed_torque(arm, soil, kc_nom, q[i], qd[i], qdd[i], m_nom[i])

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
    lo = v.min(axis=(1, 2))
    hi = v.max(axis=(1, 2))
    w = cfg.eta_window
    n = lo.shape[0]
    lo_w = np.stack([lo[max(0, k - w): k + w + 1].min(0) for k in range(n)])
    hi_w = np.stack([hi[max(0, k - w): k + w + 1].max(0) for k in range(n)])
    lo_w, hi_w = np.minimum(lo_w, 0.0), np.maximum(hi_w, 0.0)
    if envelope is not None:
        e = np.asarray(envelope).max(axis=1)
        e_w = np.stack([e[max(0, k - w): k + w + 1].max(0) for k in range(n)])
        lo_w, hi_w = lo_w - e_w, hi_w + e_w
    pad = cfg.eta_margin * np.maximum(-lo_w, hi_w) + cfg.eta_floor
    return lo_w - pad, hi_w + pad


def with_gains(model: "Model", cfg: Config, gains: ctl.Gains) -> "Model":
    """The model with new gains and everything that depends on them recomputed, in JAX
    (differentiable): the design model (Phi, Gam), two-rate's noise inflation of
    Omega_eta (Kp * noise + Kv * observer_vel_bound) and B_d Omega_eta. Keeps the sets
    consistent with the loop when gains are tuned."""
    two_rate = cfg.structure == "two_rate"
    phi, gam, b_s = ctl.design_model(gains.kp, gains.kv, cfg.ts, two_rate)
    pad = (gains.kp * model.noise + gains.kv * cfg.observer_vel_bound) if two_rate else jnp.zeros(3)
    lo, hi = model.eta_lo_base - pad, model.eta_hi_base + pad
    tmpl = sets.Template(model.normals, model.vertex_maps)
    w_sup = jnp.stack([sets.segment_integral_supports(tmpl, b_s[j], cfg.ts, lo[:, j], hi[:, j])
                       for j in range(3)], axis=1)
    return replace(model, gains=gains, phi=phi, gam=gam, eta_lo=lo, eta_hi=hi, w_support=w_sup)


@functools.partial(jax.jit, static_argnums=0)
def _set_arrays(cfg: Config, arm: Arm, q0):
    """The initial set (M,) and D(q0), in one compiled call."""
    template = _template(cfg)
    e0, v0 = np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)
    init = sets.box_supports(template, jnp.array([-e0, -v0]), jnp.array([e0, v0]))
    return init, dyn.mass_matrix(arm, q0, 0.0)


def build_model(cfg: Config) -> Model:
    """Everything a rollout needs that does not change per sample (IK, Omega_eta, sets)."""
    cfg.validate()
    arm = arms_of(cfg)
    soil = soil_of(cfg)
    ref, idx, _ = reference(cfg, arm)
    q, qd, qdd = ref.q[idx], ref.qd[idx], ref.qdd[idx]
    kc_nom, rho_nom = jnp.asarray(np.mean(cfg.kc_range)), jnp.asarray(np.mean(cfg.rho_range))
    m_nom = jax.jit(nominal_payload)(arm, soil, rho_nom, ref.q, ref.qd, 1e-3)[idx]
    gains = ctl.Gains(*(jnp.asarray(getattr(cfg, k), float) for k in ("kp", "kv", "p11", "p12", "p22", "r")))
    noise = jnp.full(3, np.deg2rad(cfg.noise_deg))
    template = _template(cfg)
    two_rate = cfg.structure == "two_rate"
    ts, ns, n = cfg.ts, cfg.n_sub, cfg.n_steps
    if two_rate:
        d_shift = np.zeros((n, 3, 2))
    else:
        qk, qdk, qddk = (np.asarray(a[::ns]) for a in (q, qd, qdd))
        d_e = qk[1:] - qk[:-1] - ts * qdk[:-1] - ts**2 / 2 * qddk[:-1]
        d_v = qdk[1:] - qdk[:-1] - ts * qddk[:-1]
        d_shift = np.stack([d_e, d_v], axis=-1)
    corner = jax.jit(eta_corner_values, static_argnums=3)(arm, soil, (q, qd, qdd, m_nom), cfg)
    envelope = None
    if cfg.eta_method == "envelope":
        envelope = jax.jit(eta_envelope_values, static_argnums=3)(arm, soil, (q, qd, qdd, m_nom), cfg)
    lo, hi = eta_bounds(corner, cfg, envelope)
    init, d0 = _set_arrays(cfg, arm, q[0])
    wn = cfg.pd_wn
    model = Model(
        arm_nom=arm, soil=soil, gains=gains, noise=noise, kc_nom=kc_nom, rho_nom=rho_nom,
        knots_x=jnp.asarray(cfg.knots_x), ref_q=q, ref_qd=qd, ref_qdd=qdd, payload_nom=m_nom,
        d_shift=jnp.asarray(d_shift), phi=jnp.zeros((3, 2, 2)), gam=jnp.zeros((3, 2)),
        eta_lo=jnp.asarray(lo), eta_hi=jnp.asarray(hi), eta_lo_base=jnp.asarray(lo), eta_hi_base=jnp.asarray(hi),
        w_support=jnp.zeros((n, 3, cfg.n_dirs)),
        init_support=jnp.broadcast_to(init, (3, init.shape[0])),
        normals=template.normals, vertex_maps=template.vertex_maps,
        pd_kp=jnp.diag(d0) * wn**2, pd_kd=jnp.diag(d0) * 2 * wn,
        obs_alpha=jnp.full(3, cfg.observer_alpha), obs_beta=jnp.full(3, cfg.observer_beta),
        torque_limit=jnp.asarray(cfg.torque_limit, float), da_limit=jnp.asarray(cfg.da_limit, float),
    )
    return jax.jit(with_gains, static_argnums=1)(model, cfg, gains)


def nominal_sample(model: Model, key=None) -> Sample:
    """Mid-range soil everywhere, zero initial error, the nominal arm."""
    k = model.knots_x.shape[0]
    return Sample(arm=model.arm_nom, kc=jnp.full(k, model.kc_nom), rho=jnp.full(k, model.rho_nom),
                  key=jax.random.key(0) if key is None else key, x0=jnp.zeros((3, 2)))


# ---------------------------------------------------------------- plant
class PlantState(NamedTuple):
    q: jnp.ndarray
    qd: jnp.ndarray
    payload: jnp.ndarray


def plant_derivative(arm: Arm, soil: Soil, knots_x, kc_k, rho_k, y: PlantState, tau):
    """(d/dt of the plant state, qdd, tau_L) with soil properties read at the tip's x."""
    tip = kin.tip_position(arm, y.q)
    jac = kin.tip_jacobian(arm, y.q)
    v = jac @ y.qd
    kc = soil_mod.soil_profile_value(knots_x, kc_k, tip[0])
    rho = soil_mod.soil_profile_value(knots_x, rho_k, tip[0])
    tl = -jac.T @ soil_mod.soil_force(soil, tip, v, kc)
    qdd = dyn.forward_dynamics(arm, y.q, y.qd, tau, tl, y.payload)
    return PlantState(y.qd, qdd, soil_mod.payload_rate(soil, tip, v, rho)), qdd, tl


def rk4_step(fun, y, dt):
    """Classical RK4 for a pytree state; returns (y_next, aux of the first stage)."""
    k1, aux = fun(y)
    add = lambda a, b, c: jax.tree_util.tree_map(lambda u, w: u + c * w, a, b)  # noqa: E731
    k2, _ = fun(add(y, k1, dt / 2))
    k3, _ = fun(add(y, k2, dt / 2))
    k4, _ = fun(add(y, k3, dt))
    y_next = jax.tree_util.tree_map(lambda u, a, b, c, d: u + dt / 6 * (a + 2 * b + 2 * c + d), y, k1, k2, k3, k4)
    return y_next, aux


# ---------------------------------------------------------------- estimator pieces
def _template_of(model: Model):
    return sets.Template(model.normals, model.vertex_maps)


def rollout(model: Model, sample: Sample, spec: LoopSpec):
    """One dig. Returns a dict of per-control-step arrays (leading axis n_steps).

    Keys: t, q, qd, q_des, q_meas, tau, tau_load, depth, payload, tip, tip_des,
    tip_err, e, e_dot, delta_a, cost_bound, cost, contained, eta_in, w_in, eta_peak,
    set_support (n, 3, M), track_bound, empty, finite.
    """
    tmpl = _template_of(model)
    use_sets = spec.controller != "pd"
    ts, ns = spec.ts, spec.n_sub
    dt = ts / ns
    arm, soil, g = sample.arm, model.soil, model.gains
    p = ctl.p_blocks(g)
    kc_nom = model.kc_nom

    q0 = model.ref_q[0] - sample.x0[:, 0]
    qd0 = model.ref_qd[0] - sample.x0[:, 1]
    y0 = PlantState(q0, qd0, jnp.zeros((), q0.dtype))

    def deriv(tau, y):
        d, qdd, tl = plant_derivative(arm, soil, model.knots_x, sample.kc, sample.rho, y, tau)
        return d, (qdd, tl)

    def step(carry, k):
        y, h_pred, q_meas_prev, obs = carry
        i0 = k * ns
        key_k = jax.random.fold_in(sample.key, k)
        n_noise = ns if spec.two_rate else 1  # single-rate measures once per period
        noise = jax.random.uniform(key_k, (n_noise, 3), minval=-1.0, maxval=1.0) * model.noise
        q_meas = y.q + noise[0]
        qdes, qddes, qdddes = model.ref_q[i0], model.ref_qd[i0], model.ref_qdd[i0]
        x_true = jnp.stack([qdes - y.q, qddes - y.qd], axis=-1)  # (3, 2)
        e_meas = qdes - q_meas
        lo, hi = e_meas - model.noise, e_meas + model.noise

        if use_sets:
            h_r, empty = jax.vmap(sets.intersect_strip, (None, 0, 0, 0))(tmpl, h_pred, lo, hi)
            # An empty set means the data contradict the bounds: flagged, then restart
            # from the strip times the prediction's e_dot range.
            ext_pred = jax.vmap(sets.extent, (None, 0))(tmpl, h_pred)
            reset = jax.vmap(lambda l, u, a, b: sets.box_supports(tmpl, jnp.stack([l, a]), jnp.stack([u, b])))(
                lo, hi, ext_pred[2], ext_pred[3])
            h_r = jnp.where(empty[:, None], reset, h_r)
            phi_r = rf.r_and(jax.vmap(sets.rfunction, (None, 0, 0))(tmpl, h_pred, x_true),
                             sets.strip_rfunction(x_true, lo, hi))
            contained = phi_r >= -spec.containment_tol
            ext = jax.vmap(sets.extent, (None, 0))(tmpl, h_r)
            track_bound = jnp.maximum(-ext[0], ext[1])
            x_hat = jnp.stack([0.5 * (ext[0] + ext[1]), 0.5 * (ext[2] + ext[3])], axis=-1)
        else:
            h_r = h_pred
            empty = jnp.zeros(3, bool)
            contained = jnp.ones(3, bool)
            track_bound = jnp.full(3, jnp.nan)
            qd_fd = jnp.where(k > 0, (q_meas - q_meas_prev) / ts, model.ref_qd[0])
            x_hat = jnp.stack([e_meas, qddes - qd_fd], axis=-1)

        e_hat, v_hat = x_hat[:, 0], x_hat[:, 1]
        feedback = g.kp * e_hat + g.kv * v_hat
        if spec.two_rate:
            c0 = jnp.zeros((3, 2))
        else:
            c0 = -model.gam * feedback[:, None] + model.d_shift[k]
        w_sup = model.w_support[k]

        if use_sets:
            h0 = jax.vmap(sets.linear_map, (None, 0, 0, 0))(tmpl, h_r, model.phi, c0) + w_sup
            verts = jax.vmap(sets.vertices, (None, 0))(tmpl, h0)
            if spec.controller == "paper":
                da, bound_x = jax.vmap(ctl.min_max_correction, (0, 0, 0, 0, None, None))(
                    verts, model.gam, p, g.r, 24, model.da_limit)
            else:
                da = jnp.zeros(3)
                bound_x = jnp.max(jnp.einsum("jki,jil,jkl->jk", verts, p, verts), axis=-1)
            h_next = h0 - (model.gam @ model.normals.T) * da[:, None]
        else:
            da = jnp.zeros(3)
            bound_x = jnp.full(3, jnp.nan)
            h_next = h_pred

        q_hat, qd_hat = qdes - e_hat, qddes - v_hat
        acc = qdddes + feedback + da
        lim = model.torque_limit

        def ctc(qh, qdh, a, i):
            return ctl.computed_torque(model.arm_nom, soil, kc_nom, qh, qdh, a, model.payload_nom[i])

        if spec.controller == "pd":
            tau0 = ctl.pd_torque(model.arm_nom, q_meas, e_meas, qddes - qd_fd, model.pd_kp, model.pd_kd,
                                 model.payload_nom[i0])
        else:
            tau0 = ctc(q_hat, qd_hat, acc, i0)
        tau0 = jnp.clip(tau0, -lim, lim)

        def sub(sc, j):
            y, obs = sc
            i = i0 + j
            if spec.two_rate and spec.controller != "pd":
                th, thd, a_prev = obs
                th = th + dt * thd + 0.5 * dt**2 * a_prev
                thd = thd + dt * a_prev
                resid = (y.q + noise[j]) - th
                th = th + model.obs_alpha * resid
                thd = thd + model.obs_beta / dt * resid
                a = model.ref_qdd[i] + g.kp * (model.ref_q[i] - th) + g.kv * (model.ref_qd[i] - thd) + da
                tau = jnp.clip(ctc(th, thd, a, i), -lim, lim)
                obs = (th, thd, a)
            else:
                a, tau = acc, tau0
            y_next, (qdd, tl) = rk4_step(lambda yy: deriv(tau, yy), y, dt)
            if spec.two_rate:
                # eta of the continuous design model (8): e_dd = -Kp e - Kv e_dot - da + eta
                e_i, v_i = model.ref_q[i] - y.q, model.ref_qd[i] - y.qd
                eta = model.ref_qdd[i] - qdd + g.kp * e_i + g.kv * v_i + da
            else:
                eta = a - qdd  # eta(s) = a_k - qdd(s) of the sampled-data model
            return (y_next, obs), (eta, tau, tl)

        (y1, obs), (eta_s, tau_s, tl_s) = jax.lax.scan(sub, (y, obs), jnp.arange(ns))
        x_next = jnp.stack([model.ref_q[i0 + ns] - y1.q, model.ref_qd[i0 + ns] - y1.qd], axis=-1)
        cost = jnp.einsum("ji,jil,jl->j", x_next, p, x_next) + g.r * da**2
        cost_bound = bound_x
        w_true = x_next - jnp.einsum("jab,jb->ja", model.phi, x_true) - c0 + model.gam * da[:, None]
        w_in = jax.vmap(sets.rfunction, (None, 0, 0))(tmpl, w_sup, w_true) >= -spec.containment_tol
        eta_in = jnp.all((eta_s >= model.eta_lo[k] - 1e-12) & (eta_s <= model.eta_hi[k] + 1e-12), axis=0)
        tip = kin.tip_position(arm, y.q)
        tip_des = kin.tip_position(model.arm_nom, qdes)
        finite = jnp.all(jnp.isfinite(y1.q)) & jnp.all(jnp.isfinite(y1.qd)) & jnp.all(jnp.abs(y1.q) < 1e3)
        out = dict(
            t=k * ts, q=y.q, qd=y.qd, q_des=qdes, q_meas=q_meas, tau=tau_s[0], tau_peak=jnp.max(jnp.abs(tau_s), 0),
            tau_chatter=jnp.sum(jnp.diff(tau_s, axis=0) ** 2, axis=0),
            tau_load=tl_s[0], depth=soil_mod.cut_depth(soil, tip), payload=y.payload, tip=tip, tip_des=tip_des,
            tip_err=jnp.linalg.norm(tip - tip_des), e=x_true[:, 0], e_dot=x_true[:, 1], x_hat=x_hat,
            delta_a=da, cost_bound=cost_bound, cost=cost, contained=contained, eta_in=eta_in, w_in=w_in,
            eta_peak=jnp.max(jnp.abs(eta_s), 0), set_support=h_r, track_bound=track_bound, empty=empty,
            finite=finite,
        )
        return (y1, h_next, q_meas, obs), out

    obs0 = (q0, qd0, model.ref_qdd[0])
    carry0 = (y0, model.init_support, q0, obs0)
    body = jax.checkpoint(step) if spec.remat else step
    _, out = jax.lax.scan(body, carry0, jnp.arange(spec.n_steps))
    return out
