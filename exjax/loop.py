"""The closed loop, wired from its stages (``rollout``): plant -> measurement ->
information-set estimator -> controller -> inner loop and plant, with the monitor's
soundness flags computed beside them from the true state.

Each control period k (``spec.ts``):
  measurement   ``measure``: the noisy angle, its strip |e - e_meas| <= N;
  estimator     ``estimator.update``: Omega_r and the point estimate;
  controller    ``CONTROLLERS[spec.controller]``, chosen once: its ``estimate`` (the
                posterior; pd: finite differences) and ``command`` (the outer feedback,
                delta_a on the predicted set, the estimator's prediction for k + 1);
  inner loop    ``inner_period``: n_sub plant substeps (``plant.step``); two-rate, at every
                substep, ``inner_control``: the inner observer (``observer.predict``/``correct``),
                computed torque at its estimate, the payload estimate;
  monitor       ``monitor.substep`` at every substep, ``monitor.record`` over the period:
                containment, eta and w in their bounds, every premise, the tube;
  estimator     ``close_period``: the prediction for k + 1 with the period's own Omega_eta
                (A60, A63, A70), cut by its 1 ms angle samples (A61, A62).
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
from exjax.model import disagreement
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


CONTROLLERS = {Controller.PAPER: SetController(ctl.correction_minmax),
               Controller.CTC: SetController(ctl.correction_none), Controller.PD: PDController()}
"""Each controller's estimate and command stages, chosen once per rollout (at trace time)."""


def saturate(model, tau):
    """The torque the actuators deliver: the command clipped to the per-joint limits."""
    return jnp.clip(tau, -model.ctrl.torque_limit, model.ctrl.torque_limit)


def _soil_rates(model, spec, i, qdh):
    """The joint rates the computed torque's soil estimate takes its direction from (``spec.soil_ff``)."""
    return model.ref.qd[i] if spec.soil_ff is SoilFeedforward.PLAN else qdh


def _ctc(model, spec, i, qh, qdh, a, payload_hat):
    """Computed torque at the estimate; its soil force's direction as ``spec.soil_ff`` says."""
    return ctl.computed_torque(model.arm_nom, model.ctrl.soil, model.ctrl.kc_nom, qh, qdh, a, payload_hat,
                               _soil_rates(model, spec, i, qdh))


def soil_accel(model, spec, i, qh, qdh, payload_hat):
    """(3,) s = D_h^-1 tl^: the acceleration the computed torque's soil estimate stands for, at its
    own mass matrix (A71; zero unless ``spec.soil_shift``). Known to the controller."""
    if not spec.soil_shift:
        return jnp.zeros_like(qh)
    tl = soil_mod.load_torque(model.arm_nom, model.ctrl.soil, qh, _soil_rates(model, spec, i, qdh), model.ctrl.kc_nom)
    return dyn.solve3(dyn.mass_matrix(model.arm_nom, qh, payload_hat), tl)


def inner_control(model, spec, obs, q_meas, i, da, m_k, dt):
    """One 1 ms step of the two-rate inner loop on its angle sample ``q_meas``: the inner
    observer's predict and correct, the acceleration it commands, computed torque at its
    estimate (before saturation), the payload estimate and A63's depth bounds (``m_k``: the
    period's |a - qdd| bound). Returns (obs, a, tau_cmd, the payload the torque took, depths, and
    the soil estimate's acceleration, ``soil_accel``)."""
    g = model.ctrl.gains
    th, thd, a_prev, m_hat, front_hat = obs
    th, thd = obs_mod.correct(*obs_mod.predict(th, thd, a_prev, dt), q_meas, model.ctrl.obs_alpha,
                              model.ctrl.obs_beta, dt)
    a = model.ref.qdd[i] + g.kp * (model.ref.q[i] - th) + g.kv * (model.ref.qd[i] - thd) + da
    if spec.payload_estimate is PayloadEstimate.ESTIMATED:
        # payload swept along the estimated tip path, nominal rho (explicit Euler)
        tip_h = kin.tip_position(model.arm_nom, th)
        v_h = kin.tip_jacobian(model.arm_nom, th) @ thd
        m_use = m_hat
        dm, dfront = soil_mod.payload_rates(model.soil, tip_h, v_h, model.ctrl.rho_nom, front_hat, m_hat,
                                            spec.payload_model)
        m_hat, front_hat = m_hat + dt * dm, front_hat + dt * dfront
    else:
        m_use = model.ref.payload[i]
    tau_cmd = _ctc(model, spec, i, th, thd, a, m_use)
    depths = sample_depths(model, q_meas, th, thd, a, m_k, dt) if spec.depth_samples else jnp.full(2, jnp.inf)
    return (th, thd, a, m_hat, front_hat), a, tau_cmd, m_use, depths, soil_accel(model, spec, i, th, thd, m_use)


def inner_period(model, sample, spec, arm, y, obs, noise, i0, cmd: Command, inner_loop: bool):
    """The period's n_sub plant substeps. Two-rate: the inner observer and computed torque
    at every substep on their own angle samples; single-rate and pd: the held torque."""
    soil, dt = model.soil, spec.ts / spec.n_sub
    soil_true = true_soil(model, sample)
    inner = spec.two_rate and inner_loop
    m_k = model.bounds.mismatch_bound[i0 // spec.n_sub]

    def sub(sc, j):
        y, obs = sc
        i = i0 + j
        if inner:
            obs, a, tau_cmd, m_use, depths, s_hat = inner_control(model, spec, obs, y.q + noise[j], i, cmd.da,
                                                                  m_k, dt)
            tau = saturate(model, tau_cmd)
        else:
            a, tau, tau_cmd = cmd.acc, cmd.tau0, cmd.tau0_cmd
            m_use = model.ref.payload[i]
            depths, s_hat = jnp.full(2, jnp.inf), jnp.zeros(3, y.q.dtype)
        y_next, (qdd, tl, tip_i, qdd_range) = plant.step(arm, soil_true, model.knots_x, sample.kc, sample.rho, y,
                                                            tau, dt, spec.integrator, spec.plant_steps,
                                                            spec.payload_model, spec.soil_contact)
        th_i, thd_i = (obs[0], obs[1]) if inner else (y.q, y.qd)
        rec = mon.substep(model, spec, arm, y, i, a, qdd, qdd_range, tl, tip_i, tau, m_use, th_i, thd_i, cmd.da,
                          s_hat)
        depths = jnp.append(depths, soil.ground_z - tip_i[1])  # and the true one, for the monitor
        # the tip error as a vector: the monitor's record takes the contour error from it
        return (y_next, obs), Substeps(*rec, tau_cmd, tip_i - model.ref.tip[i], depths, m_use, s_hat)

    (y1, obs), subs = jax.lax.scan(sub, (y, obs), jnp.arange(spec.n_sub))
    return y1, obs, subs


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
    delta = (model.ctrl.noise + dt * (jnp.abs(thd) + model.bounds.premise_scale[1])
             + 0.5 * dt**2 * (jnp.abs(a) + m_bound))
    joints = kin.joint_positions(arm, q_meas)
    dz_dq = joints[-1, 0] - joints[:3, 0]  # the teeth's height per joint angle (tip_jacobian's second row)
    rise = jnp.abs(dz_dq) @ delta + 0.5 * delta @ r @ delta
    return jnp.stack([model.soil.ground_z - joints[-1, 1] + rise,
                      model.ctrl.soil.ground_z - kin.tip_position(arm, th)[1]])



def close_period(model, spec, tmpl, sums, held, k, i0, noise, cmd: Command, subs: Substeps, uses_sets: bool):
    """The estimator at the end of period k, with what its substeps showed: the period's
    Omega_eta from the |a| it commanded (A60), the depths its angle samples allow (A63) and the
    payload its model took (A70); the prediction for k + 1 with it, cut by the e_dot interval of
    the period's 1 ms samples (A61) and by their slabs (A62). Returns (the prediction's supports,
    the period's bound, the cuts' empty flags, the e_dot interval (2, 3))."""
    dt = spec.ts / spec.n_sub
    w_prior = model.est.w_support[k]
    depths = None
    if spec.depth_samples and uses_sets:  # ground - teeth over the period, true and estimated (A63)
        depths = jnp.stack([soil_mod.depth_below(model.soil, jnp.max(subs.depths[:, 0])),
                            soil_mod.depth_below(model.ctrl.soil, jnp.max(subs.depths[:, 1]))])
    pay = (jnp.min(subs.m_use), jnp.max(subs.m_use))
    if spec.soil_shift and uses_sets:  # the soil estimate as a known shift where tighter (A71)
        if depths is None:
            raise ValueError("soil_shift needs the period's depth samples (depth_samples, with rate_strip; A71)")
        dis = eta_period.shifted_bound(model.bounds, w_prior, k, subs.s_hat, subs.accel, sums, held, tmpl.normals,
                                       depths, pay)
    else:
        dis = eta_period.period_bound(model.bounds, w_prior, k, jnp.max(jnp.abs(subs.accel), axis=0), sums, depths,
                                      pay)
    # A61's recursion under a + s where shifted: a - qdd = -s + (a + s - qdd), |a + s - qdd| <= M'
    accel = subs.accel + jnp.where(dis.shifted, subs.s_hat, 0.0)
    h_next = cmd.h_next + (dis.w_support - w_prior) if uses_sets else cmd.h_next
    cut_empty, rate = jnp.zeros(3, bool), jnp.stack([jnp.full(3, -jnp.inf), jnp.full(3, jnp.inf)])
    if spec.rate_strip and uses_sets:
        plan_q, plan_qd = (jax.lax.dynamic_slice_in_dim(x, i0, spec.n_sub + 1) for x in (model.ref.q, model.ref.qd))
        e_meas = subs.e - noise  # the period's 1 ms angle samples, as errors
        lo_v, hi_v = est.rate_interval(e_meas, accel, plan_q, plan_qd, dt, model.ctrl.noise, dis.mismatch, ROUND_OUT)
        h_next, cut_empty = est.cut_rate(tmpl, h_next, lo_v, hi_v)
        rate = jnp.stack([lo_v, hi_v])
        if spec.sample_slabs:
            slabs = est.sample_slabs(e_meas, accel, plan_q, plan_qd, dt, model.ctrl.noise, dis.mismatch, ROUND_OUT)
            h_next, empty2 = est.cut_slabs(tmpl, h_next, *slabs)
            cut_empty = cut_empty | empty2
    return h_next, dis, cut_empty, rate


def check_agree(model, spec):
    """Raise ValueError where the model was built for another loop than ``spec``: another
    controller, structure, step or payload model than its own spec's (``model.MODEL_FIELDS``),
    the plan on another substep grid, or a horizon longer than the model's. Static data and
    shapes only, so it costs nothing at run time."""
    if model.spec is not None and (bad := disagreement(model.spec, spec)):
        raise ValueError(f"this spec's {', '.join(bad)} is not the loop the model was built for (build the model "
                         "and the spec from one Config)")
    periods, n_grid = model.bounds.eta_lo.shape[-2], model.ref.q.shape[-2]
    if n_grid != periods * spec.n_sub + 1 or model.est.w_support.shape[-3] != periods:
        raise ValueError(f"the model's plan has {n_grid} substep points for {periods} periods; this spec has "
                         f"{spec.n_sub} substeps per period (build the model and the spec from one Config)")
    if spec.n_steps > periods:
        raise ValueError(f"this spec runs {spec.n_steps} periods; the model covers {periods}")


def rollout(model, sample, spec=None):
    """One dig: a ``lax.scan`` over control periods that wires the stages. ``spec``: the loop,
    by default the model's own (``model.spec``). Returns a ``Step`` of per-control-step arrays
    (leading axis n_steps); the fields at the plant's rate are per-period peaks over every 1 ms
    substep, or (e_sub, tip_err_sub) every substep."""
    spec = model.spec if spec is None else spec
    if spec is None:
        raise ValueError("this model has no spec of its own (build it with build_model): pass the loop's spec")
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
    held = ctl.held_responses(g.kp, g.kv, spec.ts, spec.n_sub) if spec.soil_shift else None  # A71's shift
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
        h_next, dis, cut_empty, rate = close_period(model, spec, tmpl, sums, held, k, i0, noise, cmd, subs,
                                                    ctrl.uses_sets)
        out = mon.record(model, spec, tmpl, p, b_dt, arm, k, i0, y, y1, obs1, x_true, meas, post, contained, margin,
                         cmd, subs, dis, cut_empty, rate)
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
