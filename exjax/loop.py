"""The closed loop, wired from its stages (``rollout``): plant -> measurement ->
information-set estimator -> controller -> inner loop and plant, with the monitor's
soundness flags computed beside them from the true state.

Each control period k (``spec.ts``):
  measurement   ``measure``: the noisy angle, its strip |e - e_meas| <= N;
  estimator     ``estimator.update``: Omega_r and the point estimate;
  controller    ``CONTROLLERS[spec.controller]``, chosen once: its ``estimate`` (the
                posterior; pd: finite differences) and ``command`` (the outer feedback,
                delta_a on the predicted set, the estimator's prediction for k + 1);
  inner loop    ``inner_period``: n_sub plant substeps; two-rate: the inner observer
                (``observer.predict``/``correct``) and computed torque at every substep;
  monitor       ``record``: containment, eta and w in their bounds, every premise, the tube.
What the stages hand each other and the per-step outputs are the records of ``exjax.records``.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from exjax import control as ctl
from exjax import dynamics as dyn
from exjax import eta_period
from exjax import estimator as est
from exjax import kinematics as kin
from exjax import monitor as mon
from exjax import observer as obs_mod
from exjax import plant
from exjax import sets
from exjax import soil as soil_mod
from exjax.config import Controller, PayloadEstimate, SoilFeedforward
from exjax.params import replace
from exjax.records import Command, Measurement, Step, Substeps, as_arrays  # noqa: F401  (re-exported)

ROUND_OUT = 1e-12  # [rad, rad/s] outward rounding of the exact sets (initial set, measurement strip)


def n_noise(spec) -> int:
    """Angle-noise values per control period that the loop consumes."""
    return spec.n_sub if spec.two_rate else 1


def true_arm(model, sample):
    """The plant's arm: the nominal one with the sample's mass and inertia scale."""
    a = model.arm_nom
    return replace(a, mass=a.mass * sample.mass_scale, inertia=a.inertia * sample.mass_scale)


def true_soil(model, sample):
    """The plant's soil: the model's with the sample's contact length (A59)."""
    return replace(model.soil, contact_length=sample.contact_length)


def measure(model, spec, y, noise, k, i0, q_meas_prev):
    q_meas = y.q + noise[0]
    e_meas = model.ref.q[i0] - q_meas
    # outward-rounded by ROUND_OUT: a true state exactly on the strip's edge (noise at its
    # bound) stays inside after round-off (the search finds that edge)
    lo, hi = e_meas - model.ctrl.noise - ROUND_OUT, e_meas + model.ctrl.noise + ROUND_OUT
    qd_fd = jnp.where(k > 0, (q_meas - q_meas_prev) / spec.ts, model.ref.qd[0])
    return Measurement(q_meas, e_meas, lo, hi, qd_fd, jnp.all(jnp.abs(noise) <= model.ctrl.noise))


def _feedback(model, spec, post: est.Posterior, k):
    """(feedback Kp e_hat + Kv e_dot_hat, the design model's known input c0)."""
    g = model.ctrl.gains
    feedback = g.kp * post.x_hat[:, 0] + g.kv * post.x_hat[:, 1]
    c0 = jnp.zeros((3, 2)) if spec.two_rate else -model.est.gam * feedback[:, None] + model.ref.d_shift[k]
    return feedback, c0


@dataclasses.dataclass(frozen=True)
class SetController:
    """paper and ctc: the information-set estimator, computed torque on its estimate, and
    the outer correction ``correction`` (``control.correction_minmax`` or ``correction_none``)
    on the predicted set."""
    correction: Callable
    inner_loop: bool = True  # two-rate: CTC on the inner observer at every substep
    uses_sets: bool = True  # the prediction for k + 1 takes the period's Omega_eta (A60)

    def estimate(self, model, spec, tmpl, h_pred, meas: Measurement, x_true, i0):
        """(posterior, contained, margin): Omega_r, and the monitor's flags on it."""
        post = est.update(tmpl, h_pred, meas.lo, meas.hi)
        contained, margin = mon.containment(tmpl, h_pred, x_true, meas.lo, meas.hi, model.ctrl.noise,
                                            spec.containment_tol)
        return post, contained, margin

    def command(self, model, spec, tmpl, p, post: est.Posterior, meas: Measurement, k, i0, h_pred):
        """delta_a on the predicted set, the prediction for k + 1, the held torque (single-rate)."""
        g = model.ctrl.gains
        feedback, c0 = _feedback(model, spec, post, k)
        h0 = est.predict(tmpl, post.h, model.est.phi, c0, model.est.w_support[k])
        verts = jax.vmap(sets.vertices, (None, 0))(tmpl, h0)
        # |delta_a| held inside the bound the a-priori tube rests on (inf where none), so that
        # the tube needs no premise on it; the cost bound is the exact max at the applied da
        limit = jnp.minimum(model.ctrl.da_limit, model.bounds.da_bound[k])
        da, bound_x = self.correction(verts, model.est.gam, p, g.r, limit)
        acc = model.ref.qdd[i0] + feedback + da
        tau0 = _ctc(model, spec, i0, model.ref.q[i0] - post.x_hat[:, 0], model.ref.qd[i0] - post.x_hat[:, 1],
                    acc, model.ref.payload[i0])
        return Command(da, bound_x, est.shift(tmpl, h0, model.est.gam, da), c0, acc, saturate(model, tau0), tau0)


@dataclasses.dataclass(frozen=True)
class PDController:
    """The baseline: PD on the measurement and a finite-difference rate, no sets, no delta_a."""
    inner_loop: bool = False
    uses_sets: bool = False

    def estimate(self, model, spec, tmpl, h_pred, meas: Measurement, x_true, i0):
        nan = jnp.full(3, jnp.nan)
        x_hat = jnp.stack([meas.e_meas, model.ref.qd[i0] - meas.qd_fd], axis=-1)
        return est.Posterior(h_pred, jnp.zeros(3, bool), x_hat, nan, nan), jnp.ones(3, bool), nan

    def command(self, model, spec, tmpl, p, post: est.Posterior, meas: Measurement, k, i0, h_pred):
        feedback, c0 = _feedback(model, spec, post, k)
        tau0 = ctl.pd_torque(model.arm_nom, meas.q_meas, meas.e_meas, model.ref.qd[i0] - meas.qd_fd, model.ctrl.pd_kp,
                             model.ctrl.pd_kd, model.ref.payload[i0])
        da = jnp.zeros(3)
        return Command(da, jnp.full(3, jnp.nan), h_pred, c0, model.ref.qdd[i0] + feedback + da,
                       saturate(model, tau0), tau0)


CONTROLLERS = {Controller.PAPER: SetController(ctl.correction_minmax), Controller.CTC: SetController(ctl.correction_none),
               Controller.PD: PDController()}
"""Each controller's estimate and command stages, chosen once per rollout (at trace time)."""


def saturate(model, tau):
    """The torque the actuators deliver: the command clipped to the per-joint limits."""
    return jnp.clip(tau, -model.ctrl.torque_limit, model.ctrl.torque_limit)


def _ctc(model, spec, i, qh, qdh, a, payload_hat):
    """Computed torque at the estimate; its soil force's direction as ``spec.soil_ff`` says."""
    qd_soil = model.ref.qd[i] if spec.soil_ff is SoilFeedforward.PLAN else None
    return ctl.computed_torque(model.arm_nom, model.ctrl.soil, model.ctrl.kc_nom, qh, qdh, a, payload_hat, qd_soil)


def inner_period(model, sample, spec, arm, y, obs, noise, i0, cmd: Command, inner_loop: bool):
    """The period's n_sub plant substeps. Two-rate: the inner observer and computed torque
    at every substep on their own angle samples; single-rate and pd: the held torque."""
    g, soil, dt = model.ctrl.gains, model.soil, spec.ts / spec.n_sub
    soil_true = true_soil(model, sample)
    inner = spec.two_rate and inner_loop
    m_k = model.bounds.mismatch_bound[i0 // spec.n_sub]

    def sub(sc, j):
        y, obs = sc
        i = i0 + j
        if inner:
            th, thd, a_prev, m_hat, front_hat = obs
            th, thd = obs_mod.correct(*obs_mod.predict(th, thd, a_prev, dt), y.q + noise[j],
                                      model.ctrl.obs_alpha, model.ctrl.obs_beta, dt)
            a = model.ref.qdd[i] + g.kp * (model.ref.q[i] - th) + g.kv * (model.ref.qd[i] - thd) + cmd.da
            if spec.payload_estimate is PayloadEstimate.ESTIMATED:
                # payload swept along the estimated tip path, nominal rho (explicit Euler)
                tip_h = kin.tip_position(model.arm_nom, th)
                v_h = kin.tip_jacobian(model.arm_nom, th) @ thd
                m_use = m_hat
                dm, dfront = soil_mod.payload_rates(soil, tip_h, v_h, model.ctrl.rho_nom, front_hat, m_hat,
                                                    spec.payload_model)
                m_hat, front_hat = m_hat + dt * dm, front_hat + dt * dfront
            else:
                m_use = model.ref.payload[i]
            tau_cmd = _ctc(model, spec, i, th, thd, a, m_use)
            tau = saturate(model, tau_cmd)
            obs = (th, thd, a, m_hat, front_hat)
            depths = sample_depths(model, y.q + noise[j], th, thd, a, m_k, dt) if spec.depth_samples else jnp.full(2, jnp.inf)
        else:
            a, tau, tau_cmd = cmd.acc, cmd.tau0, cmd.tau0_cmd
            m_use = model.ref.payload[i]
            depths = jnp.full(2, jnp.inf)
        y_next, (qdd, tl, tip_i, qdd_range) = plant.step(arm, soil_true, model.knots_x, sample.kc, sample.rho, y, tau,
                                                            dt, spec.integrator, spec.plant_steps, spec.payload_model,
                                                            spec.soil_contact)
        th_i, thd_i = (obs[0], obs[1]) if inner else (y.q, y.qd)
        rec = _substep_record(model, spec, arm, y, i, a, qdd, qdd_range, tl, tip_i, tau, m_use, th_i, thd_i, cmd.da)
        depths = jnp.append(depths, soil.ground_z - tip_i[1])  # and the true one, for the monitor
        return (y_next, obs), (*rec, tau_cmd, tip_i - model.ref.tip[i], depths, m_use)  # tip error vector: contour in record

    (y1, obs), subs = jax.lax.scan(sub, (y, obs), jnp.arange(spec.n_sub))
    return y1, obs, Substeps(*subs)


def sample_depths(model, q_meas, th, thd, a, m_bound, dt):
    """(2,) A63, before the depth's softplus (monotone, so taken once per period on the max):
    a bound on ground - teeth height over the substep from its angle sample, and the same for
    the controller's own estimated state (its soil force's depth). |q - q_meas| <= N + dt (|thd|
    + E1) + dt^2 / 2 (|a| + M) =: delta over the substep (the noise bound, the stated
    observer-rate error, |a - qdd| <= M); the teeth then lie at most |dz/dq| delta + delta' R delta
    / 2 below the sample's, R_ik the reach from joint max(i, k) to the teeth (d2 tip / dq_i dq_k
    = -(tip - joint_max(i,k))) (docs/estimator.md, A63)."""
    arm = model.arm_nom
    reach = jnp.cumsum(arm.length[::-1])[::-1]  # (3,) links from joint m to the teeth, end to end
    r = reach[jnp.maximum(jnp.arange(3)[:, None], jnp.arange(3)[None, :])]
    delta = model.ctrl.noise + dt * (jnp.abs(thd) + model.bounds.premise_scale[1]) + 0.5 * dt**2 * (jnp.abs(a) + m_bound)
    joints = kin.joint_positions(arm, q_meas)
    dz_dq = joints[-1, 0] - joints[:3, 0]  # the teeth's height per joint angle (tip_jacobian's second row)
    rise = jnp.abs(dz_dq) @ delta + 0.5 * delta @ r @ delta
    return jnp.stack([model.soil.ground_z - joints[-1, 1] + rise,
                      model.ctrl.soil.ground_z - kin.tip_position(arm, th)[1]])


def _substep_record(model, spec, arm, y, i, a, qdd, qdd_range, tl, tip_i, tau, m_use, th_i, thd_i, da):
    """The monitor at one substep: eta, the mismatch (at the start, and the largest |a - qdd| over
    every integrator stage: A61's premise), the tube and the premises."""
    g, soil = model.ctrl.gains, model.soil
    mismatch = a - qdd  # commanded minus realised acceleration
    e_i = model.ref.q[i] - y.q
    v_i = model.ref.qd[i] - y.qd
    # the a-priori tube at this instant (inf where none: ratio 0)
    tube_r = jnp.stack([jnp.abs(e_i) / model.bounds.tube_e[i], jnp.abs(v_i) / model.bounds.tube_edot[i]])
    if spec.two_rate:
        # eta of the continuous design model (8): e_dd = -Kp e - Kv e_dot - da + eta,
        # = mismatch + the inner observer's error seen through (Kp, Kv)
        eta = model.ref.qdd[i] - qdd + g.kp * e_i + g.kv * v_i + da
    else:
        eta = mismatch  # eta(s) = a_k - qdd(s) of the sampled-data model
    tip_err_i = jnp.linalg.norm(tip_i - model.ref.tip[i])
    # premises checked at every substep: the observer's error (two-rate), the payload
    # error (in kg, and over its premise at the true payload), the true cut depth, the elastic contact's |shear| <= 1 (its force within
    # k_c b h, A58; 0 for the fade); with diagnostics, the mismatch split into the soil
    # torque's and the friction's part (through the true D^-1) and the rest
    # (payload and the rigid-body terms at the estimated state)
    prem = jnp.stack([jnp.abs(th_i - y.q), jnp.abs(thd_i - y.qd),
                      mon.payload_premise(model.bounds, i // spec.n_sub, y.payload, m_use),
                      jnp.broadcast_to(jnp.maximum(soil_mod.cut_depth(soil, tip_i), soil_mod.cut_depth(
                          soil, kin.tip_position(model.arm_nom, th_i))), (3,)),
                      jnp.broadcast_to(jnp.linalg.norm(y.shear), (3,))])
    if spec.diagnostics:
        d_true = dyn.mass_matrix(arm, y.q, y.payload)
        qd_soil = model.ref.qd[i] if spec.soil_ff is SoilFeedforward.PLAN else thd_i  # as _ctc
        tl_hat = soil_mod.load_torque(model.arm_nom, model.ctrl.soil, th_i, qd_soil, model.ctrl.kc_nom)
        m_soil = dyn.solve3(d_true, tl - tl_hat)
        m_fric = dyn.solve3(d_true, dyn.friction(arm, y.qd) - dyn.friction(model.arm_nom, thd_i))
        prem = jnp.concatenate([prem, jnp.stack([jnp.abs(m_soil), jnp.abs(m_fric), jnp.abs(mismatch - m_soil - m_fric),
                                                 v_i, th_i - y.q, thd_i - y.qd])])
    return eta, mismatch, jnp.maximum(a - qdd_range[0], qdd_range[1] - a), tau, tl, a, e_i, tip_err_i, tube_r, prem


def cost_floor(b_dt, p, eta, da, r):
    """(3,) a lower bound on the guaranteed cost bound of ANY set of the paper's form whose
    Omega_eta is an interval at every instant holding 0 and the realised eta (even one
    chosen for this very sample): such a prediction set holds a point plus the reach
    R = {sum_i b_dt[i] u_i : |u_i| <= |eta_i| / 2}, symmetric, and for every r in R the
    max of x' P x over it is at least r' P r. Evaluated at the two points of R extreme in e
    and in e_dot. b_dt: (3, n_sub, 2) the design model's input response times the substep
    (eta held over each substep); eta: (n_sub, 3). docs/estimator.md, "The cost's floor"."""
    h = 0.5 * jnp.abs(eta).T  # (3, n_sub)
    sgn = jnp.sign(b_dt)  # (3, n_sub, 2): the bang-bang input extreme in e, in e_dot
    pts = jnp.einsum("jn,jna,jnc->jca", h, b_dt, sgn)  # (3, 2 points, 2 coordinates)
    quad = jnp.einsum("jca,jab,jcb->jc", pts, p, pts)
    return jnp.max(quad, axis=-1) + r * da**2


def record(model, spec, tmpl, p, b_dt, arm, k, i0, y, y1, obs, x_true, meas: Measurement, post: est.Posterior,
           contained, margin, cmd: Command, s: Substeps, dis: eta_period.PeriodBound, cut_empty=False, rate=None):
    """The monitor over the period, and every per-step output (``Step``); eta and w are held
    against the period's Omega_eta ``dis`` as the estimator used it."""
    g, b = model.ctrl.gains, model.bounds
    da = cmd.da
    prem_peak = jnp.max(s.premise[:, :8], axis=0)
    x_next = jnp.stack([model.ref.q[i0 + spec.n_sub] - y1.q, model.ref.qd[i0 + spec.n_sub] - y1.qd], axis=-1)
    # the ratio to the edge on eta's side: lo < 0 < hi (Omega_eta contains 0, and a zero
    # edge would make the ratio meaningless: a where() guard here gave NaN gradients)
    eta_ratio = jnp.max(jnp.maximum(s.eta / dis.hi, s.eta / dis.lo), axis=0)
    cost = jnp.einsum("ji,jil,jl->j", x_next, p, x_next) + g.r * da**2
    w_true = x_next - jnp.einsum("jab,jb->ja", model.est.phi, x_true) - cmd.c0 + model.est.gam * da[:, None]
    tip = kin.tip_position(arm, y.q)
    tip_des = kin.tip_position(model.arm_nom, model.ref.q[i0])
    finite = jnp.all(jnp.isfinite(y1.q)) & jnp.all(jnp.isfinite(y1.qd)) & jnp.all(jnp.abs(y1.q) < 1e3)
    mis_peak = jnp.max(s.mismatch_stages, 0)  # |a - qdd| at every integrator stage (A61)
    # each stated premise's largest realised value over its bound, in records.PREMISES' order
    prem_ratios = jnp.stack([jnp.max(prem_peak[0] / b.premise_scale[0]), jnp.max(prem_peak[1] / b.premise_scale[1]),
                             prem_peak[2, 1], prem_peak[3, 0] / b.depth_bound[k],
                             jnp.max(jnp.max(jnp.abs(s.accel), 0) / b.accel_bound), jnp.max(mis_peak / dis.mismatch),
                             y1.payload / b.payload_cap])
    cut = jax.lax.dynamic_slice_in_dim(model.ref.in_cut, i0, spec.n_sub)
    # the contour error (kin.contour_error) over the period's substeps at once
    normals = jax.lax.dynamic_slice_in_dim(model.ref.tip_normal, i0, spec.n_sub)
    contour = jax.vmap(kin.contour_error)(s.tip_vec, normals)
    out = dict(
        t=k * spec.ts, q=y.q, qd=y.qd, q_des=model.ref.q[i0], q_meas=meas.q_meas, tau=s.tau[0],
        tau_peak=jnp.max(jnp.abs(s.tau), 0), tau_chatter=jnp.sum(jnp.diff(s.tau, axis=0) ** 2, axis=0),
        payload_hat=obs[3], tau_load=s.tau_load[0], depth=soil_mod.cut_depth(model.soil, tip), payload=y.payload,
        tip=tip, tip_des=tip_des, tip_err=jnp.linalg.norm(tip - tip_des), e=x_true[:, 0], e_dot=x_true[:, 1],
        x_hat=post.x_hat, delta_a=da, cost_bound=cmd.cost_bound, cost=cost,
        cost_floor=cost_floor(b_dt, p, s.eta, da, g.r), contained=contained,
        eta_in=mon.eta_in(s.eta, dis.lo, dis.hi), eta_halfwidth=jnp.maximum(-dis.lo, dis.hi),
        w_in=mon.disturbance_in(tmpl, dis.w_support, w_true, spec.containment_tol),
        eta_peak=jnp.max(jnp.abs(s.eta), 0), mismatch_peak=mis_peak, mismatch_in=mis_peak <= dis.mismatch,
        accel_peak=jnp.max(jnp.abs(s.accel), 0),
        payload_err=y.payload - (obs[3] if spec.payload_estimate is PayloadEstimate.ESTIMATED
                                 else model.ref.payload[i0]),
        observer_peak=jnp.max(jnp.abs(s.eta - s.mismatch), 0), set_support=post.h, track_bound=post.track_bound,
        edot_halfwidth=post.edot_halfwidth, empty=post.empty | cut_empty, rate_interval=rate, finite=finite, noise_in=meas.noise_in, e_sub=s.e,
        tip_err_sub=s.tip_err, tip_err_peak=jnp.max(s.tip_err),
        e_peak=jnp.maximum(jnp.max(jnp.abs(s.e), axis=0), jnp.abs(x_next[:, 0])), margin=margin,
        eta_ratio=eta_ratio, tube_ratio=jnp.max(s.tube, axis=0), eps_peak=prem_peak[:2],
        payload_err_peak=prem_peak[2, 0], payload_err_ratio=prem_peak[2, 1],
        depth_peak=prem_peak[3, 0],
        # within the envelope, and (A63) the true depth at every substep within its sample's bound
        depth_in=~(prem_peak[3, 0] > b.depth_bound[k]) & ~jnp.any(s.depths[:, 2] > s.depths[:, 0] + 1e-12),
        contact_in=~(prem_peak[4, 0] > 1.0 + 1e-9),  # the cutting force within k_c b h (A58)
        payload_in=~(y1.payload > b.payload_cap),  # NaN (a failed sample) is counted as failed, not here
        # the largest realised value over its stated premise (above 1: the premise broke). Not the
        # contact's |shear| (contact_in checks it): it sits at 1 in steady cutting by the contact's
        # construction (A58), and in this max it hid every other premise from the premise search
        premise_ratio=jnp.max(prem_ratios), premise_ratios=prem_ratios,
        da_in=~(jnp.abs(da) > b.da_bound[k] * (1 + 1e-9)),
        observer_ratio=b.free_space[k] * jnp.max(jnp.abs(s.eta - s.mismatch), 0) / b.observer_noise_bound,
        # Omega_eta and the tube cover saturation up to the stated excess (0: none)
        torque_in=~jnp.any(jnp.abs(s.tau_cmd) > (model.ctrl.torque_limit + model.ctrl.torque_excess) * (1 + 1e-12), axis=0),
        tau_cmd_peak=jnp.max(jnp.abs(s.tau_cmd), 0),
        e_cut_peak=jnp.max(jnp.where(cut[:, None], jnp.abs(s.e), 0.0), 0),
        tip_cut_peak=jnp.max(jnp.where(cut, s.tip_err, 0.0)), contour_cut_peak=jnp.max(jnp.where(cut, contour, 0.0)),
    )
    if spec.diagnostics:
        out.update(m_soil_peak=prem_peak[5], m_fric_peak=prem_peak[6], m_rest_peak=prem_peak[7],
                   edot_sub=s.premise[:, 8], eps_sub=s.premise[:, 9:11], tau_sub=s.tau, tau_load_sub=s.tau_load,
                   eta_sub=s.eta)
    return Step(**out)


def check_agree(model, spec):
    """Raise ValueError where the model was built for another loop than ``spec`` (the static
    part): the plan on another substep grid, or a horizon longer than the model's. Shapes
    only, so it costs nothing at run time."""
    periods, n_grid = model.bounds.eta_lo.shape[-2], model.ref.q.shape[-2]
    if n_grid != periods * spec.n_sub + 1 or model.est.w_support.shape[-3] != periods:
        raise ValueError(f"the model's plan has {n_grid} substep points for {periods} periods; this spec has "
                         f"{spec.n_sub} substeps per period (build the model and the spec from one Config)")
    if spec.n_steps > periods:
        raise ValueError(f"this spec runs {spec.n_steps} periods; the model covers {periods}")


def rollout(model, sample, spec):
    """One dig: a ``lax.scan`` over control periods that wires the stages. Returns a ``Step``
    of per-control-step arrays (leading axis n_steps); the fields at the plant's rate are
    per-period peaks over every 1 ms substep, or (e_sub, tip_err_sub) every substep."""
    check_agree(model, spec)
    if sample.noise.shape[-2:] != (n_noise(spec), 3) or sample.noise.shape[0] < spec.n_steps:
        raise ValueError(f"the realisation's noise has shape {sample.noise.shape}; this loop consumes "
                         f"({spec.n_steps}, {n_noise(spec)}, 3)")
    tmpl = sets.Template(model.est.normals, model.est.vertex_maps)
    arm = true_arm(model, sample)
    ctrl = CONTROLLERS[spec.controller]
    p = ctl.p_blocks(model.ctrl.gains)  # the cost's P blocks: once per rollout, not per period
    g = model.ctrl.gains  # the design model's response to eta held over each substep (the cost's floor)
    b_dt = ctl.design_model(g.kp, g.kv, spec.ts, spec.two_rate, n_quad=spec.n_sub)[2] * (spec.ts / spec.n_sub)
    sums = eta_period.input_response_sums(tmpl, ctl.design_model(g.kp, g.kv, spec.ts, spec.two_rate)[2], spec.ts)

    def period(carry, xs):
        y, h_pred, q_meas_prev, obs = carry
        k, noise = xs  # noise: (n_noise, 3) this period's angle noise [rad]
        i0 = k * spec.n_sub
        x_true = jnp.stack([model.ref.q[i0] - y.q, model.ref.qd[i0] - y.qd], axis=-1)  # (3, 2), for the monitor
        meas = measure(model, spec, y, noise, k, i0, q_meas_prev)
        post, contained, margin = ctrl.estimate(model, spec, tmpl, h_pred, meas, x_true, i0)
        cmd = ctrl.command(model, spec, tmpl, p, post, meas, k, i0, h_pred)
        y1, obs1, subs = inner_period(model, sample, spec, arm, y, obs, noise, i0, cmd, ctrl.inner_loop)
        # the period's Omega_eta from the |a| it commanded (A60), and the prediction with it
        w_prior = model.est.w_support[k]
        depths = (jnp.stack([soil_mod.depth_below(model.soil, jnp.max(subs.depths[:, 0])), soil_mod.depth_below(model.ctrl.soil, jnp.max(
            subs.depths[:, 1]))]) if spec.depth_samples and ctrl.uses_sets else None)  # the period's (A63)
        dis = eta_period.period_bound(model.bounds, w_prior, k, jnp.max(jnp.abs(subs.accel), axis=0), sums, depths,
                                      (jnp.min(subs.m_use), jnp.max(subs.m_use)))  # A70
        h_next = cmd.h_next + (dis.w_support - w_prior) if ctrl.uses_sets else cmd.h_next
        cut_empty, rate = jnp.zeros(3, bool), jnp.stack([jnp.full(3, -jnp.inf), jnp.full(3, jnp.inf)])
        if spec.rate_strip and ctrl.uses_sets:  # and by the e_dot interval of the period's 1 ms samples (A61)
            plan_q, plan_qd = (jax.lax.dynamic_slice_in_dim(x, i0, spec.n_sub + 1) for x in (model.ref.q, model.ref.qd))
            lo_v, hi_v = est.rate_interval(subs.e - noise, subs.accel, plan_q, plan_qd, spec.ts / spec.n_sub,
                                           model.ctrl.noise, dis.mismatch, ROUND_OUT)
            h_next, cut_empty = est.cut_rate(tmpl, h_next, lo_v, hi_v)
            rate = jnp.stack([lo_v, hi_v])
            if spec.sample_slabs:
                h_next, e2 = est.cut_slabs(tmpl, h_next, *est.sample_slabs(subs.e - noise, subs.accel, plan_q, plan_qd,
                                                                        spec.ts / spec.n_sub, model.ctrl.noise,
                                                                        dis.mismatch, ROUND_OUT))
                cut_empty = cut_empty | e2
        out = record(model, spec, tmpl, p, b_dt, arm, k, i0, y, y1, obs1, x_true, meas, post, contained, margin, cmd, subs,
                     dis, cut_empty, rate)
        return (y1, h_next, meas.q_meas, obs1), out

    q0 = model.ref.q[0] - sample.x0[:, 0]
    y0 = plant.initial_state(arm, q0, model.ref.qd[0] - sample.x0[:, 1])
    # the inner observer starts from the plan (it does not know the initial error),
    # one substep before t = 0 so that its first prediction lands on t = 0
    dt = spec.ts / spec.n_sub
    th0 = model.ref.q[0] - dt * model.ref.qd[0]
    obs0 = (th0, model.ref.qd[0] - dt * model.ref.qdd[0], model.ref.qdd[0], jnp.zeros((), q0.dtype),
            kin.tip_position(model.arm_nom, th0)[0])
    body = jax.checkpoint(period) if spec.remat else period
    _, out = jax.lax.scan(body, (y0, model.est.init_support, q0, obs0),
                          (jnp.arange(spec.n_steps), sample.noise[: spec.n_steps]))
    return out
