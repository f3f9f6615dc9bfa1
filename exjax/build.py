"""Config -> Model: ``build_model(config)`` makes the traced model of one study once (the
plan by IK on the substep grid, the controller's beliefs, Omega_eta by the configured method,
the set template, the a-priori tube); ``with_gains`` recomputes what depends on the gains
(differentiable, for tuning); ``nominal_sample`` and ``noise_from_key`` make realisations
that need no sampler."""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exjax import control as ctl
from exjax import disturbance as dist
from exjax import eta_period
from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import observer as obs_mod
from exjax import sets
from exjax import soil as soil_mod
from exjax import trajectory as traj
from exjax import tube as tube_mod
from exjax.config import Config, PayloadModel
from exjax.loop import ROUND_OUT, n_noise
from exjax.model import Bounds, ControllerModel, EstimatorModel, LoopSpec, Model, Reference, Sample, spec_of
from exjax.params import DEFAULT_COULOMB, DEFAULT_VISCOUS, Arm, Soil, default_arm, default_soil, replace


def arms_of(cfg: Config):
    k = cfg.friction_scale
    return default_arm(com_fraction=cfg.com_fraction, inertia_about=cfg.inertia_about,
                       viscous=np.asarray(DEFAULT_VISCOUS) * k, coulomb=np.asarray(DEFAULT_COULOMB) * k)


def soil_of(cfg: Config) -> Soil:
    s = default_soil(width=cfg.width, psi=cfg.psi, bucket_volume=cfg.bucket_volume, contact_length=cfg.contact_length)
    return replace(s, ground_z=jnp.asarray(cfg.ground_z), kc_range=jnp.asarray(cfg.kc_range),
                   rho_range=jnp.asarray(cfg.rho_range), speed_eps=jnp.asarray(cfg.speed_eps))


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


def nominal_payload(arm: Arm, soil: Soil, rho, q, qd, dt, model: PayloadModel = PayloadModel.FRONT):
    """Payload the controller expects along the desired path (nominal rho; Heun's rule on
    the plan's grid, the cut front integrated with it)."""
    tip = jax.vmap(kin.tip_position, (None, 0))(arm, q)
    vel = jax.vmap(lambda qq, vv: kin.tip_jacobian(arm, qq) @ vv)(q, qd)

    def rates(i, m, f):
        return soil_mod.payload_rates(soil, tip[i], vel[i], rho, f, m, model)

    def heun(carry, i):
        m, f = carry
        dm0, df0 = rates(i, m, f)
        dm1, df1 = rates(i + 1, m + dt * dm0, f + dt * df0)
        m1, f1 = m + 0.5 * dt * (dm0 + dm1), f + 0.5 * dt * (df0 + df1)
        return (m1, f1), m1

    _, m = jax.lax.scan(heun, (jnp.zeros((), tip.dtype), tip[0, 0]), jnp.arange(q.shape[0] - 1))
    return jnp.concatenate([jnp.zeros(1, m.dtype), m])


class GainsKey(NamedTuple):
    """The Config fields ``with_gains`` reads, and only those: its static argument where it
    is compiled, so configurations that differ elsewhere share the program. A field read
    there but missing here fails at once (AttributeError), never silently."""
    structure: str
    eta_method: str
    ts: float
    n_sub: int
    observer_angle_bound_deg: tuple
    observer_rate_bound_deg: tuple
    observer_vel_bound: float

    @classmethod
    def of(cls, cfg: Config) -> "GainsKey":
        return cls(*(getattr(cfg, f) for f in cls._fields))


def with_gains(model: "Model", cfg: Config, gains: ctl.Gains) -> "Model":
    """The model with new gains and everything that depends on them recomputed, in JAX
    (differentiable): the design model (Phi, Gam), two-rate's inflation of Omega_eta by
    what the inner observer's error commands (stated: Kp * noise + Kv * observer_vel_bound;
    derived: ``disturbance.derived_eta_parts``) and B_d Omega_eta. Keeps the sets consistent with the
    loop when gains are tuned."""
    two_rate = cfg.structure == "two_rate"
    phi, gam, b_s = ctl.design_model(gains.kp, gains.kv, cfg.ts, two_rate)
    mis_bound, pad = dist.METHODS[cfg.eta_method].pad(model, cfg, gains.kp, gains.kv)
    lo, hi = model.bounds.eta_lo_base - pad, model.bounds.eta_hi_base + pad
    g_noise, _ = obs_mod.l1_gains(model.bounds.obs_resp, gains.kp, gains.kv, cfg.ts / cfg.n_sub)
    tmpl = sets.Template(model.est.normals, model.est.vertex_maps)
    w_sup = jnp.stack([sets.segment_integral_supports(tmpl, b_s[j], cfg.ts, lo[:, j], hi[:, j])
                       for j in range(3)], axis=1)
    # the a-priori tube is computed on the host for the build's gains (``apriori_tube``):
    # with new gains it is unknown, marked inf, until recomputed
    inf = jnp.inf
    b = model.bounds
    return replace(model, ctrl=replace(model.ctrl, gains=gains),
                   est=replace(model.est, phi=phi, gam=gam, w_support=w_sup),
                   bounds=replace(b, eta_lo=lo, eta_hi=hi, mismatch_bound=mis_bound,
                                  observer_noise_bound=model.ctrl.noise * g_noise, tube_e=jnp.full_like(b.tube_e, inf),
                                  tube_edot=jnp.full_like(b.tube_edot, inf), da_bound=jnp.full_like(b.da_bound, inf)))


_with_gains_jit = jax.jit(with_gains, static_argnums=1)  # cfg: a GainsKey


def tube_defined(cfg: Config) -> bool:
    """Whether the configuration has an a-priori tube: two-rate, derived or structured
    Omega_eta, with sets (it may still fail to settle: ``tube.TubeDiverged``)."""
    return cfg.structure == "two_rate" and cfg.eta_method in ("derived", "structured") and cfg.controller != "pd"


def apriori_tube(model: Model, cfg: Config, with_split: bool = False):
    """The a-priori tube of the two-rate loop under the derived Omega_eta (``exjax.tube``),
    or None where it is not defined (single-rate, the PD baseline, the stated methods);
    with_split: (tube, ``tube.split``: its parts at each joint's peak). Raises
    ``tube.TubeDiverged`` where delta_a's bound has no fixed point."""
    if not tube_defined(cfg):
        return None
    g = model.ctrl.gains
    _, _, b_s = ctl.design_model(g.kp, g.kv, cfg.ts, True)
    eta = np.maximum(-np.asarray(model.bounds.eta_lo), np.asarray(model.bounds.eta_hi))
    plan = (model.ref.q, model.ref.qd, model.ref.qdd, np.asarray(model.bounds.mismatch_bound), eta,
            np.asarray(model.bounds.eps0), np.asarray(g.kp), np.asarray(g.kv))
    tb = tube_mod.compute(cfg, *plan, np.asarray(g.r), np.asarray(model.est.phi), np.asarray(model.est.gam),
                          np.asarray(b_s), np.asarray(ctl.p_blocks(g)))
    return (tb, tube_mod.split(cfg, tb, *plan)) if with_split else tb


@functools.partial(jax.jit, static_argnums=(0, 1))
def _set_arrays(n_dirs: int, ts: float, e0, v0, arm: Arm, q, qd):
    """The initial set (M,), D(q0), the desired tip path (S, 2) and the planned tip velocity
    (S, 2). Static: the template's size and Ts only, so that configurations share the program."""
    template = sets.make_template(n_dirs, ts)
    init = sets.box_supports(template, jnp.stack([-e0, -v0]) - ROUND_OUT, jnp.stack([e0, v0]) + ROUND_OUT)
    return (init, dyn.mass_matrix(arm, q[0], 0.0), jax.vmap(kin.tip_position, (None, 0))(arm, q),
            jax.vmap(lambda qi, qdi: kin.tip_jacobian(arm, qi) @ qdi)(q, qd))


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
    m_nom = np.asarray(jax.jit(nominal_payload, static_argnums=6)(arm, soil, rho_nom, ref.q, ref.qd, 1e-3,
                                                                PayloadModel(cfg.payload_model)))[idx]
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
    post_gain, post_const, post_soil, post_payload = (
        eta_period.posterior_affine(arm, soil, (q, qd, qdd, m_nom), cfg, dinv) if cfg.eta_method == "structured" else
        (np.zeros((n, 3, 3)), np.full((n, 3), np.inf), np.zeros((n, 2, 3)), eta_period.no_payload_cells(n)))
    lim = dist.premise_limits(arm, soil, q, m_nom, cfg)
    resp = obs_mod.responses(cfg.observer_alpha, cfg.observer_beta, ts / ns)
    dt_sub = ts / ns
    e0, v0 = np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)
    eps0 = np.stack([np.full(3, e0) + 0.5 * dt_sub**2 * np.abs(np.asarray(qdd[0])), np.full(3, v0)], axis=-1)
    init, d0, ref_tip, tip_vel = _set_arrays(cfg.n_dirs, cfg.ts, np.deg2rad(float(cfg.init_e_deg)),
                                             np.deg2rad(float(cfg.init_edot_deg)), arm, q, qd)
    tip_normal, in_cut = traj.path_frame(np.asarray(ref_tip), np.asarray(tip_vel), soil)
    wn = cfg.pd_wn
    model = Model(
        spec=spec_of(cfg),
        arm_nom=arm, soil=soil, knots_x=np.asarray(cfg.knots_x), noise_true=noise * cfg.noise_sample_scale,
        ref=Reference(q=q, qd=qd, qdd=qdd, tip=np.asarray(ref_tip), payload=m_nom, tip_normal=tip_normal, in_cut=in_cut,
                      d_shift=d_shift),
        ctrl=ControllerModel(
            soil=dist.controller_soil(soil, cfg), gains=gains, noise=noise, kc_nom=kc_nom, rho_nom=rho_nom,
            pd_kp=np.diag(np.asarray(d0)) * wn**2, pd_kd=np.diag(np.asarray(d0)) * 2 * wn,
            obs_alpha=np.full(3, cfg.observer_alpha), obs_beta=np.full(3, cfg.observer_beta),
            torque_limit=np.asarray(cfg.torque_limit, float),
            torque_excess=np.asarray(cfg.torque_excess_bound, float), da_limit=np.asarray(cfg.da_limit, float)),
        est=EstimatorModel(
            phi=np.zeros((3, 2, 2)), gam=np.zeros((3, 2)), w_support=np.zeros((n, 3, cfg.n_dirs)),
            init_support=np.broadcast_to(np.asarray(init), (3, init.shape[0])),
            normals=template.normals, vertex_maps=template.vertex_maps),
        bounds=Bounds(
            eta_lo=np.asarray(lo), eta_hi=np.asarray(hi), eta_lo_base=np.asarray(lo), eta_hi_base=np.asarray(hi),
            dinv_abs=dinv, mismatch_bound=np.zeros((n, 3)),
            obs_resp=obs_mod.Responses(*(np.asarray(r) for r in resp)), eps0=eps0,
            observer_noise_bound=np.zeros(3), free_space=traj.free_space_mask(np.asarray(ref_tip), cfg),
            tube_e=np.zeros((n * ns + 1, 3)), tube_edot=np.zeros((n * ns + 1, 3)), da_bound=np.zeros((n, 3)),
            **lim,
            premise_scale=np.deg2rad(np.stack([cfg.observer_angle_bound_deg, cfg.observer_rate_bound_deg]))
            if cfg.eta_method == "structured" else np.full((2, 3), np.inf),
            payload_error=np.asarray(dist.payload_error_bound(lim["depth_bound"], soil.width, cfg)
                                     if cfg.eta_method in ("derived", "structured")
                                     else np.full(n, np.inf)),
            payload_error_affine=np.asarray(dist.affine_premise(cfg), float),
            accel_bound=np.asarray(cfg.accel_bound if cfg.eta_method in ("derived", "structured") else (np.inf,) * 3,
                                   float),
            post_gain=post_gain, post_const=post_const, post_soil=post_soil, post_payload=post_payload),
    )
    # without its spec, so that configurations that differ only in the loop share the program
    model = replace(_with_gains_jit(replace(model, spec=None), GainsKey.of(cfg), gains), spec=model.spec)
    try:
        tube = apriori_tube(model, cfg)
    except tube_mod.TubeDiverged:  # no a-priori bound for these gains: the tube stays inf (unknown),
        tube = None  # the loop and every other check run; the summary says the tube did not settle
    if tube is not None:
        model = replace(model, bounds=replace(model.bounds, tube_e=jnp.asarray(tube.e),
                                              tube_edot=jnp.asarray(tube.edot), da_bound=jnp.asarray(tube.da)))
    return model


def nominal_sample(model: Model, spec: LoopSpec, key=None) -> Sample:
    """Mid-range soil everywhere, zero initial error, the nominal arm and contact length; noise
    uniform in its bound from ``key`` (default key(0))."""
    k = model.knots_x.shape[0]
    noise = noise_from_key(model, spec, jax.random.key(0) if key is None else key)
    return Sample(kc=jnp.full(k, model.ctrl.kc_nom), rho=jnp.full(k, model.ctrl.rho_nom), noise=noise,
                  x0=jnp.zeros((3, 2)), mass_scale=jnp.ones(3), contact_length=model.soil.contact_length)


def noise_from_key(model: Model, spec: LoopSpec, key):
    """(n_steps, n_noise, 3) angle noise uniform in +- noise_true: period k's values from
    fold_in(key, k), so any prefix of the dig has the same noise."""
    def period(k):
        return jax.random.uniform(jax.random.fold_in(key, k), (n_noise(spec), 3), minval=-1.0, maxval=1.0)

    return jax.vmap(period)(jnp.arange(spec.n_steps)) * model.noise_true
