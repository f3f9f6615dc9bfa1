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
from exjax import disturbance as dist
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import observer as obs_mod
from exjax import rfunctions as rf
from exjax import sets
from exjax import soil as soil_mod
from exjax import trajectory as traj
from exjax import tube as tube_mod
from exjax.config import Config
from exjax.params import (DEFAULT_COULOMB, DEFAULT_VISCOUS, Arm, Soil, default_arm, default_soil, pytree_dataclass,
                          replace)


ROUND_OUT = 1e-12  # [rad, rad/s] outward rounding of the exact sets (initial set, measurement strip)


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
    payload_estimate: str = "plan"  # plan | estimated (two-rate: along the observer's path)
    diagnostics: bool = False  # also split the realised mismatch into its ingredients (slower)


@pytree_dataclass
class Model:
    """Traced static model of one study (arrays only)."""

    arm_nom: Arm
    soil: Soil
    soil_ctl: Soil  # the controller's soil model (its own force-fade speed, comp_speed_eps)
    gains: ctl.Gains
    noise: jnp.ndarray  # (3,) half-width of the angle noise the controller assumes [rad]
    noise_true: jnp.ndarray  # (3,) half-width of the noise sampled (wider to break the assumption)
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
    dinv_abs: jnp.ndarray  # (n_steps, 3, 3) bound on |D^-1| elementwise (derived method)
    mismatch_bound: jnp.ndarray  # (n_steps, 3) bound on |a - qdd| the method assumes (diagnostic)
    obs_resp: obs_mod.Responses  # impulse responses of the inner observer's error (derived)
    eps0: jnp.ndarray  # (3, 2) bound on the observer's first predicted error
    init_support: jnp.ndarray  # (3, M) initial information set
    normals: jnp.ndarray  # (M, 2) template
    vertex_maps: jnp.ndarray  # (M, 2, 2)
    pd_kp: jnp.ndarray  # (3,) torque gains of the PD baseline [N m/rad]
    pd_kd: jnp.ndarray
    obs_alpha: jnp.ndarray
    obs_beta: jnp.ndarray
    torque_limit: jnp.ndarray  # (3,)
    da_limit: jnp.ndarray  # ()
    ref_tip: jnp.ndarray  # (n_steps*n_sub + 1, 2) desired tip position on the substep grid [m]
    observer_noise_bound: jnp.ndarray  # (3,) l1 bound of |Kp eps0 + Kv eps1| from the angle noise alone
    free_space: jnp.ndarray  # (n_steps,) 1 in the periods from 1 s to the plan's first soil contact, else 0
    tube_e: jnp.ndarray  # (n_steps*n_sub + 1, 3) a-priori bound on |e| at every substep [rad] (inf: none)
    tube_edot: jnp.ndarray  # (n_steps*n_sub + 1, 3) the same for |e_dot| [rad/s]
    da_bound: jnp.ndarray  # (n_steps, 3) bound on |delta_a| the tube rests on [rad/s^2] (inf: none)
    depth_bound: jnp.ndarray  # (n_steps,) cut depth the envelope assumes per period [m] (inf: none)
    payload_cap: jnp.ndarray  # () heaviest payload the |D^-1| bound covers [kg] (inf: none)
    premise_scale: jnp.ndarray  # (2, 3) stated observer-error bounds (structured) [rad, rad/s] (inf: none)
    payload_error: jnp.ndarray  # () stated payload-error bound [kg] (inf: none)
    accel_bound: jnp.ndarray  # (3,) stated |a| bound [rad/s^2] (inf: none)


@pytree_dataclass
class Sample:
    """One realisation of the uncertainty: every uncertain input of one dig, as arrays.

    The random sampler (``montecarlo.sample_one``) and the adversarial searches
    (``exjax.falsify``) produce the same arrays and run the same loop, and a
    realisation saved with ``falsify.save_realisation`` re-runs bit for bit.
    """

    kc: jnp.ndarray  # (K,) k_c at the knots along the cut [N/m^2]
    rho: jnp.ndarray  # (K,) rho_s at the knots [kg/m^3]
    noise: jnp.ndarray  # (n_steps, n_noise, 3) every angle-noise value the loop consumes [rad]:
    # single-rate one per period (n_noise = 1), two-rate one per substep (n_noise = n_sub);
    # the estimator's measurement at a control step is the period's first one
    x0: jnp.ndarray  # (3, 2) initial tracking error (e, e_dot) [rad, rad/s]
    mass_scale: jnp.ndarray  # (3,) true link mass and inertia over the nominal (mismatch when != 1)


def true_arm(model: "Model", sample: Sample) -> Arm:
    """The plant's arm: the nominal one with the sample's mass and inertia scale."""
    a = model.arm_nom
    return replace(a, mass=a.mass * sample.mass_scale, inertia=a.inertia * sample.mass_scale)


def n_noise(spec: "LoopSpec") -> int:
    """Angle-noise values per control period that the loop consumes."""
    return spec.n_sub if spec.two_rate else 1


def spec_of(cfg: Config) -> LoopSpec:
    return LoopSpec(controller=cfg.controller, two_rate=cfg.structure == "two_rate",
                    n_steps=cfg.n_steps, n_sub=cfg.n_sub, ts=cfg.ts, payload_estimate=cfg.payload_estimate)


def arms_of(cfg: Config):
    k = cfg.friction_scale
    return default_arm(com_fraction=cfg.com_fraction, inertia_about=cfg.inertia_about,
                       viscous=np.asarray(DEFAULT_VISCOUS) * k, coulomb=np.asarray(DEFAULT_COULOMB) * k)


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
    ref = traj.solve_ik(arm, path, jnp.asarray(gamma), cfg.ik_lambda, 1e-3)  # as mode_gamma calls it: one compile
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


def with_gains(model: "Model", cfg: Config, gains: ctl.Gains) -> "Model":
    """The model with new gains and everything that depends on them recomputed, in JAX
    (differentiable): the design model (Phi, Gam), two-rate's inflation of Omega_eta by
    what the inner observer's error commands (stated: Kp * noise + Kv * observer_vel_bound;
    derived: ``disturbance.derived_eta_parts``) and B_d Omega_eta. Keeps the sets consistent with the
    loop when gains are tuned."""
    two_rate = cfg.structure == "two_rate"
    phi, gam, b_s = ctl.design_model(gains.kp, gains.kv, cfg.ts, two_rate)
    mis_bound, pad = dist.METHODS[cfg.eta_method].pad(model, cfg, gains.kp, gains.kv)
    lo, hi = model.eta_lo_base - pad, model.eta_hi_base + pad
    g_noise, _ = obs_mod.l1_gains(model.obs_resp, gains.kp, gains.kv, cfg.ts / cfg.n_sub)
    tmpl = sets.Template(model.normals, model.vertex_maps)
    w_sup = jnp.stack([sets.segment_integral_supports(tmpl, b_s[j], cfg.ts, lo[:, j], hi[:, j])
                       for j in range(3)], axis=1)
    # the a-priori tube is computed on the host for the build's gains (``apriori_tube``):
    # with new gains it is unknown, marked inf, until recomputed
    inf = jnp.inf
    return replace(model, gains=gains, phi=phi, gam=gam, eta_lo=lo, eta_hi=hi, w_support=w_sup,
                   mismatch_bound=mis_bound, observer_noise_bound=model.noise * g_noise,
                   tube_e=jnp.full_like(model.tube_e, inf), tube_edot=jnp.full_like(model.tube_edot, inf),
                   da_bound=jnp.full_like(model.da_bound, inf))


def tube_defined(cfg: Config) -> bool:
    """Whether the configuration has an a-priori tube: two-rate, derived or structured
    Omega_eta, with sets (it may still fail to settle: ``tube.TubeDiverged``)."""
    return cfg.structure == "two_rate" and cfg.eta_method in ("derived", "structured") and cfg.controller != "pd"


def apriori_tube(model: Model, cfg: Config):
    """The a-priori tube of the two-rate loop under the derived Omega_eta (``exjax.tube``),
    or None where it is not defined (single-rate, the PD baseline, the stated methods).
    Raises ``tube.TubeDiverged`` where delta_a's bound has no fixed point."""
    if not tube_defined(cfg):
        return None
    g = model.gains
    _, _, b_s = ctl.design_model(g.kp, g.kv, cfg.ts, True)
    eta = np.maximum(-np.asarray(model.eta_lo), np.asarray(model.eta_hi))
    return tube_mod.compute(cfg, model.ref_q, model.ref_qd, model.ref_qdd, np.asarray(model.mismatch_bound), eta,
                            np.asarray(model.eps0), *(np.asarray(a) for a in (g.kp, g.kv, g.r)),
                            np.asarray(model.phi), np.asarray(model.gam), np.asarray(b_s),
                            np.asarray(ctl.p_blocks(g)))


@functools.partial(jax.jit, static_argnums=0)
def _set_arrays(cfg: Config, arm: Arm, q):
    """The initial set (M,), D(q0) and the desired tip path (S, 2), in one compiled call."""
    template = _template(cfg)
    e0, v0 = np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)
    init = sets.box_supports(template, jnp.array([-e0, -v0]) - ROUND_OUT, jnp.array([e0, v0]) + ROUND_OUT)
    return init, dyn.mass_matrix(arm, q[0], 0.0), jax.vmap(kin.tip_position, (None, 0))(arm, q)


def build_model(cfg: Config) -> Model:
    """Everything a rollout needs that does not change per sample (IK, Omega_eta, sets)."""
    cfg.validate()
    arm = arms_of(cfg)
    soil = soil_of(cfg)
    # Host-side values are NumPy until the final jit (with_gains) makes them device
    # arrays: each eager jnp operation here would be one more compile on a cold start.
    ref, idx, _ = reference(cfg, arm)
    q, qd, qdd = (np.asarray(a)[idx] for a in (ref.q, ref.qd, ref.qdd))
    kc_nom, rho_nom = np.asarray(np.mean(cfg.kc_range)), np.asarray(np.mean(cfg.rho_range))
    m_nom = np.asarray(jax.jit(nominal_payload)(arm, soil, rho_nom, ref.q, ref.qd, 1e-3))[idx]
    gains = ctl.Gains(*(np.asarray(getattr(cfg, k), float) for k in ("kp", "kv", "p11", "p12", "p22", "r")))
    noise = np.full(3, np.deg2rad(cfg.noise_deg))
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
    lo, hi, dinv = dist.METHODS[cfg.eta_method].base(arm, soil, (q, qd, qdd, m_nom), cfg)
    resp = obs_mod.responses(cfg.observer_alpha, cfg.observer_beta, ts / ns)
    dt_sub = ts / ns
    e0, v0 = np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)
    eps0 = np.stack([np.full(3, e0) + 0.5 * dt_sub**2 * np.abs(np.asarray(qdd[0])), np.full(3, v0)], axis=-1)
    init, d0, ref_tip = _set_arrays(cfg, arm, q)
    wn = cfg.pd_wn
    model = Model(
        noise_true=noise * cfg.noise_sample_scale, arm_nom=arm, soil=soil,
        soil_ctl=dist.controller_soil(soil, cfg), gains=gains, noise=noise,
        kc_nom=kc_nom, rho_nom=rho_nom,
        knots_x=np.asarray(cfg.knots_x), ref_q=q, ref_qd=qd, ref_qdd=qdd, payload_nom=m_nom,
        d_shift=d_shift, phi=np.zeros((3, 2, 2)), gam=np.zeros((3, 2)),
        eta_lo=np.asarray(lo), eta_hi=np.asarray(hi), eta_lo_base=np.asarray(lo), eta_hi_base=np.asarray(hi),
        w_support=np.zeros((n, 3, cfg.n_dirs)), dinv_abs=dinv, mismatch_bound=np.zeros((n, 3)),
        obs_resp=obs_mod.Responses(*(np.asarray(r) for r in resp)), eps0=eps0,
        init_support=np.broadcast_to(np.asarray(init), (3, init.shape[0])),
        normals=template.normals, vertex_maps=template.vertex_maps,
        pd_kp=np.diag(np.asarray(d0)) * wn**2, pd_kd=np.diag(np.asarray(d0)) * 2 * wn,
        obs_alpha=np.full(3, cfg.observer_alpha), obs_beta=np.full(3, cfg.observer_beta),
        torque_limit=np.asarray(cfg.torque_limit, float), da_limit=np.asarray(cfg.da_limit, float),
        ref_tip=np.asarray(ref_tip), observer_noise_bound=np.zeros(3),
        free_space=free_space_mask(np.asarray(ref_tip), cfg),
        tube_e=np.zeros((n * ns + 1, 3)), tube_edot=np.zeros((n * ns + 1, 3)), da_bound=np.zeros((n, 3)),
        **dist.premise_limits(arm, soil, q, m_nom, cfg),
        premise_scale=np.deg2rad(np.stack([cfg.observer_angle_bound_deg, cfg.observer_rate_bound_deg]))
        if cfg.eta_method == "structured" else np.full((2, 3), np.inf),
        payload_error=np.asarray(cfg.payload_error if cfg.eta_method in ("derived", "structured") else np.inf),
        accel_bound=np.asarray(cfg.accel_bound if cfg.eta_method in ("derived", "structured") else (np.inf,) * 3, float),
    )
    model = jax.jit(with_gains, static_argnums=1)(model, cfg, gains)
    try:
        tube = apriori_tube(model, cfg)
    except tube_mod.TubeDiverged:  # no a-priori bound for these gains: the tube stays inf (unknown),
        tube = None  # the loop and every other check run; the summary says the tube did not settle
    if tube is not None:
        model = replace(model, tube_e=jnp.asarray(tube.e), tube_edot=jnp.asarray(tube.edot),
                        da_bound=jnp.asarray(tube.da))
    return model


def free_space_mask(ref_tip, cfg: Config):
    """(n_steps,) 1.0 in the periods after the first second (the observer's initial error
    has died out: its slow mode decays as 0.975^1000 at the defaults) and before the
    plan's tip first comes within 5 cm of the ground: there the commanded-minus-realised
    acceleration is only the friction compensated at the estimated rate, so the inner
    observer's error is driven by the angle noise almost alone."""
    n, ns = cfg.n_steps, cfg.n_sub
    z = ref_tip[: n * ns, 1].reshape(n, ns)
    above = np.cumprod(np.all(z > cfg.ground_z + 0.05, axis=1)).astype(bool)
    return (above & (np.arange(n) * cfg.ts >= 1.0)).astype(float)


def nominal_sample(model: Model, spec: LoopSpec, key=None) -> Sample:
    """Mid-range soil everywhere, zero initial error, the nominal arm; noise uniform in its
    bound from ``key`` (default key(0))."""
    k = model.knots_x.shape[0]
    noise = noise_from_key(model, spec, jax.random.key(0) if key is None else key)
    return Sample(kc=jnp.full(k, model.kc_nom), rho=jnp.full(k, model.rho_nom), noise=noise,
                  x0=jnp.zeros((3, 2)), mass_scale=jnp.ones(3))


def noise_from_key(model: Model, spec: LoopSpec, key):
    """(n_steps, n_noise, 3) angle noise uniform in +- noise_true: period k's values from
    fold_in(key, k), so any prefix of the dig has the same noise."""
    def period(k):
        return jax.random.uniform(jax.random.fold_in(key, k), (n_noise(spec), 3), minval=-1.0, maxval=1.0)

    return jax.vmap(period)(jnp.arange(spec.n_steps)) * model.noise_true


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
    kc, rho = soil_mod.soil_profile_value(knots_x, jnp.stack([kc_k, rho_k], axis=-1), tip[0])
    tl = -jac.T @ soil_mod.soil_force(soil, tip, v, kc)
    qdd = dyn.forward_dynamics(arm, y.q, y.qd, tau, tl, y.payload)
    return PlantState(y.qd, qdd, soil_mod.payload_rate(soil, tip, v, rho)), qdd, tl, tip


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
    set_support (n, 3, M), track_bound, empty, finite; at the plant's rate (every
    substep): e_sub (n, n_sub, 3) and tip_err_sub (n, n_sub), their per-period peaks
    e_peak (n, 3) (the period's end state included) and tip_err_peak (n,); the signed
    containment margin (n, 3) (the R-function of the true state in Omega_r over the
    measurement strip's half-width: below 0 the set lost it) and eta_ratio (n, 3) (the largest eta over its
    bound's edge on its side, per period: above 1 eta left Omega_eta); tube_ratio (n, 2, 3): the largest
    |e| and |e_dot| over the a-priori tube at the substeps of the period (above 1 the tube failed; 0
    where there is none) and da_in (n, 3): |delta_a| inside the bound the tube rests on; the
    per-period peaks over every substep of the inner observer's error eps_peak (n, 2, 3) (angle,
    rate; zero without it), the payload error payload_err_peak (n,) [kg], the cut depth of the
    true and of the estimated state depth_peak (n,) [m] and depth_in (n,): inside the depth the envelope assumed, payload_in (n,): the payload inside the |D^-1| grid's cap; with ``spec.diagnostics`` the realised mismatch's parts m_soil_peak,
    m_fric_peak, m_rest_peak (n, 3) [rad/s^2] (the soil torque's and the friction's through the
    true D^-1, and the rest) and, at every substep, edot_sub (n, n_sub, 3) and the observer's error
    after its correction eps_sub (n, n_sub, 2, 3).
    """
    if sample.noise.shape[-2:] != (n_noise(spec), 3) or sample.noise.shape[0] < spec.n_steps:
        raise ValueError(f"the realisation's noise has shape {sample.noise.shape}; this loop consumes "
                         f"({spec.n_steps}, {n_noise(spec)}, 3)")
    tmpl = _template_of(model)
    use_sets = spec.controller != "pd"
    ts, ns = spec.ts, spec.n_sub
    dt = ts / ns
    arm, soil, g = true_arm(model, sample), model.soil, model.gains
    p = ctl.p_blocks(g)
    kc_nom = model.kc_nom

    q0 = model.ref_q[0] - sample.x0[:, 0]
    qd0 = model.ref_qd[0] - sample.x0[:, 1]
    y0 = PlantState(q0, qd0, jnp.zeros((), q0.dtype))

    def deriv(tau, y):
        d, qdd, tl, tip = plant_derivative(arm, soil, model.knots_x, sample.kc, sample.rho, y, tau)
        return d, (qdd, tl, tip)

    def step(carry, xs):
        y, h_pred, q_meas_prev, obs = carry
        k, noise = xs  # noise: (n_noise, 3) this period's angle noise [rad]
        i0 = k * ns
        q_meas = y.q + noise[0]
        noise_in = jnp.all(jnp.abs(noise) <= model.noise)  # the strip's premise (all this period's samples)
        qdes, qddes, qdddes = model.ref_q[i0], model.ref_qd[i0], model.ref_qdd[i0]
        x_true = jnp.stack([qdes - y.q, qddes - y.qd], axis=-1)  # (3, 2)
        e_meas = qdes - q_meas
        # outward-rounded by ROUND_OUT: a true state exactly on the strip's edge (noise at its
        # bound) stays inside after round-off (the search finds that edge)
        lo, hi = e_meas - model.noise - ROUND_OUT, e_meas + model.noise + ROUND_OUT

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
            margin = phi_r / model.noise  # over the strip's half-width: a fixed scale per joint
            track_bound = jnp.maximum(-ext[0], ext[1])
            edot_hw = 0.5 * (ext[3] - ext[2])
            x_hat = jnp.stack([0.5 * (ext[0] + ext[1]), 0.5 * (ext[2] + ext[3])], axis=-1)
        else:
            h_r = h_pred
            empty = jnp.zeros(3, bool)
            contained = jnp.ones(3, bool)
            margin = jnp.full(3, jnp.nan)
            track_bound = jnp.full(3, jnp.nan)
            edot_hw = jnp.full(3, jnp.nan)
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

        def ctc(qh, qdh, a, payload_hat):
            return ctl.computed_torque(model.arm_nom, model.soil_ctl, kc_nom, qh, qdh, a, payload_hat)

        if spec.controller == "pd":
            tau0 = ctl.pd_torque(model.arm_nom, q_meas, e_meas, qddes - qd_fd, model.pd_kp, model.pd_kd,
                                 model.payload_nom[i0])
        else:
            tau0 = ctc(q_hat, qd_hat, acc, model.payload_nom[i0])
        tau0 = jnp.clip(tau0, -lim, lim)

        def sub(sc, j):
            y, obs = sc
            i = i0 + j
            if spec.two_rate and spec.controller != "pd":
                th, thd, a_prev, m_hat = obs
                th = th + dt * thd + 0.5 * dt**2 * a_prev
                thd = thd + dt * a_prev
                resid = (y.q + noise[j]) - th
                th = th + model.obs_alpha * resid
                thd = thd + model.obs_beta / dt * resid
                a = model.ref_qdd[i] + g.kp * (model.ref_q[i] - th) + g.kv * (model.ref_qd[i] - thd) + da
                if spec.payload_estimate == "estimated":
                    # payload swept along the estimated tip path, nominal rho (explicit Euler)
                    tip_h = kin.tip_position(model.arm_nom, th)
                    v_h = kin.tip_jacobian(model.arm_nom, th) @ thd
                    m_use = m_hat
                    m_hat = m_hat + dt * soil_mod.payload_rate(soil, tip_h, v_h, model.rho_nom)
                else:
                    m_use = model.payload_nom[i]
                tau = jnp.clip(ctc(th, thd, a, m_use), -lim, lim)
                obs = (th, thd, a, m_hat)
            else:
                a, tau = acc, tau0
                m_use = model.payload_nom[i]
            y_next, (qdd, tl, tip_i) = rk4_step(lambda yy: deriv(tau, yy), y, dt)
            mismatch = a - qdd  # commanded minus realised acceleration
            e_i = model.ref_q[i] - y.q
            v_i = model.ref_qd[i] - y.qd
            # the a-priori tube at this instant (inf where none: ratio 0)
            tube_r = jnp.stack([jnp.abs(e_i) / model.tube_e[i], jnp.abs(v_i) / model.tube_edot[i]])
            if spec.two_rate:
                # eta of the continuous design model (8): e_dd = -Kp e - Kv e_dot - da + eta,
                # = mismatch + the inner observer's error seen through (Kp, Kv)
                eta = model.ref_qdd[i] - qdd + g.kp * e_i + g.kv * v_i + da
            else:
                eta = mismatch  # eta(s) = a_k - qdd(s) of the sampled-data model
            tip_err_i = jnp.linalg.norm(tip_i - model.ref_tip[i])
            # premises checked at every substep: the observer's error (two-rate), the payload
            # error, the true cut depth; with diagnostics, the mismatch split into the soil
            # torque's and the friction's part (through the true D^-1) and the rest
            # (payload and the rigid-body terms at the estimated state)
            th_i, thd_i = (obs[0], obs[1]) if spec.two_rate and spec.controller != "pd" else (y.q, y.qd)
            prem = jnp.stack([jnp.abs(th_i - y.q), jnp.abs(thd_i - y.qd),
                              jnp.broadcast_to(jnp.abs(y.payload - m_use), (3,)),
                              jnp.broadcast_to(jnp.maximum(soil_mod.cut_depth(soil, tip_i), soil_mod.cut_depth(
                                  soil, kin.tip_position(model.arm_nom, th_i))), (3,))])
            if spec.diagnostics:
                d_true = dyn.mass_matrix(arm, y.q, y.payload)
                tl_hat = soil_mod.load_torque(model.arm_nom, model.soil_ctl, th_i, thd_i, kc_nom)
                m_soil = dyn.solve3(d_true, tl - tl_hat)
                m_fric = dyn.solve3(d_true, dyn.friction(arm, y.qd) - dyn.friction(model.arm_nom, thd_i))
                prem = jnp.concatenate([prem, jnp.stack([jnp.abs(m_soil), jnp.abs(m_fric),
                                                         jnp.abs(mismatch - m_soil - m_fric),
                                                         v_i, th_i - y.q, thd_i - y.qd])])
            return (y_next, obs), (eta, mismatch, tau, tl, a, e_i, tip_err_i, tube_r, prem)

        (y1, obs), (eta_s, mis_s, tau_s, tl_s, a_s, e_s, tip_s, tube_s, prem_s) = jax.lax.scan(
            sub, (y, obs), jnp.arange(ns))
        prem_peak = jnp.max(prem_s[:, :7], axis=0)
        x_next = jnp.stack([model.ref_q[i0 + ns] - y1.q, model.ref_qd[i0 + ns] - y1.qd], axis=-1)
        # the ratio to the edge on eta's side: lo < 0 < hi (Omega_eta contains 0, and a zero
        # edge would make the ratio meaningless: a where() guard here gave NaN gradients)
        eta_ratio = jnp.max(jnp.maximum(eta_s / model.eta_hi[k], eta_s / model.eta_lo[k]), axis=0)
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
            payload_hat=obs[3], tau_load=tl_s[0], depth=soil_mod.cut_depth(soil, tip), payload=y.payload, tip=tip,
            tip_des=tip_des,
            tip_err=jnp.linalg.norm(tip - tip_des), e=x_true[:, 0], e_dot=x_true[:, 1], x_hat=x_hat,
            delta_a=da, cost_bound=cost_bound, cost=cost, contained=contained, eta_in=eta_in, w_in=w_in,
            eta_peak=jnp.max(jnp.abs(eta_s), 0), mismatch_peak=jnp.max(jnp.abs(mis_s), 0),
            mismatch_in=jnp.max(jnp.abs(mis_s), 0) <= model.mismatch_bound[k], accel_peak=jnp.max(jnp.abs(a_s), 0),
            payload_err=y.payload - (obs[3] if spec.payload_estimate == "estimated" else model.payload_nom[i0]),
            observer_peak=jnp.max(jnp.abs(eta_s - mis_s), 0), set_support=h_r, track_bound=track_bound, edot_halfwidth=edot_hw, empty=empty,
            finite=finite, noise_in=noise_in, e_sub=e_s, tip_err_sub=tip_s, tip_err_peak=jnp.max(tip_s),
            e_peak=jnp.maximum(jnp.max(jnp.abs(e_s), axis=0), jnp.abs(x_next[:, 0])), margin=margin,
            eta_ratio=eta_ratio, tube_ratio=jnp.max(tube_s, axis=0), eps_peak=prem_peak[:2],
            payload_err_peak=prem_peak[2, 0], depth_peak=prem_peak[3, 0], depth_in=~(prem_peak[3, 0] > model.depth_bound[k]),
            payload_in=~(y1.payload > model.payload_cap),  # NaN (a failed sample) is counted as failed, not here
            # the largest realised value over its stated premise (above 1: the premise broke)
            premise_ratio=jnp.max(jnp.stack([
                jnp.max(prem_peak[:2] / model.premise_scale), prem_peak[2, 0] / model.payload_error,
                prem_peak[3, 0] / model.depth_bound[k], jnp.max(jnp.max(jnp.abs(a_s), 0) / model.accel_bound),
                jnp.max(jnp.max(jnp.abs(mis_s), 0) / model.mismatch_bound[k]), y1.payload / model.payload_cap])),
            da_in=~(jnp.abs(da) > model.da_bound[k] * (1 + 1e-9)), observer_ratio=model.free_space[k] * jnp.max(jnp.abs(eta_s - mis_s), 0) / model.observer_noise_bound,
        )
        if spec.diagnostics:
            out.update(m_soil_peak=prem_peak[4], m_fric_peak=prem_peak[5], m_rest_peak=prem_peak[6],
                       edot_sub=prem_s[:, 7], eps_sub=prem_s[:, 8:10])
        return (y1, h_next, q_meas, obs), out

    # the inner observer starts from the plan (it does not know the initial error),
    # one substep before t = 0 so that its first prediction lands on t = 0
    dt0 = ts / ns
    obs0 = (model.ref_q[0] - dt0 * model.ref_qd[0], model.ref_qd[0] - dt0 * model.ref_qdd[0], model.ref_qdd[0],
            jnp.zeros((), q0.dtype))
    carry0 = (y0, model.init_support, q0, obs0)
    body = jax.checkpoint(step) if spec.remat else step
    _, out = jax.lax.scan(body, carry0, (jnp.arange(spec.n_steps), sample.noise[: spec.n_steps]))
    return out
