"""The monitor: soundness flags computed from the true state, apart from the estimator
(which never sees it). Is the true state in the set the estimator keeps, did the true
disturbance stay inside the bound the sets were built with, and did every premise the
bounds rest on hold? ``substep`` checks one 1 ms substep; ``record`` reduces a control
period to its per-step outputs (``records.Step``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from exjax import dynamics as dyn
from exjax import eta_period
from exjax import estimator as est
from exjax import kinematics as kin
from exjax import rfunctions as rf
from exjax import sets
from exjax import soil as soil_mod
from exjax.config import PayloadEstimate, SoilFeedforward
from exjax.records import Command, Measurement, Step, Substeps


def containment(tmpl: sets.Template, h_pred, x_true, lo, hi, noise, tol):
    """(contained (3,), margin (3,)): the true (e, e_dot) in Omega_r = prediction cut by the
    strip, by the R-function of the two; margin is that R-function over the strip's
    half-width (below 0 the set lost the true state)."""
    phi_r = rf.r_and(jax.vmap(sets.rfunction, (None, 0, 0))(tmpl, h_pred, x_true),
                     sets.strip_rfunction(x_true, lo, hi))
    return phi_r >= -tol, phi_r / noise


def disturbance_in(tmpl: sets.Template, w_support, w_true, tol):
    """(3,) the realised disturbance w_k of the design model inside B_d Omega_eta."""
    return jax.vmap(sets.rfunction, (None, 0, 0))(tmpl, w_support, w_true) >= -tol


def eta_in(eta_sub, lo, hi, tol=1e-12):
    """(3,) every substep's eta inside Omega_eta = [lo, hi] (per joint)."""
    return jnp.all((eta_sub >= lo - tol) & (eta_sub <= hi + tol), axis=0)


def payload_premise(b, k, m_true, m_use):
    """(3,): |dm| [kg] and, twice, |dm| over its premise min(pe_k, c m + d) at the true
    payload m (A54, A68; above 1: broken). Without the affine premise, |dm| / pe_k."""
    err = jnp.abs(m_true - m_use)
    c, d = b.payload_error_affine[0], b.payload_error_affine[1]
    ratio = err / jnp.minimum(b.payload_error[k], c * m_true + d)
    return jnp.stack([err, ratio, ratio])


def substep(model, spec, arm, y, i, a, qdd, qdd_range, tl, tip_i, tau, m_use, th_i, thd_i, da, s_hat):
    """The monitor at one substep: eta, the mismatch (at the start, and the largest |a - qdd| over
    every integrator stage: A61's premise, and of |a + s_hat - qdd|: A71's, s_hat the soil estimate's
    acceleration), the tube and the premises: the first fields of ``records.Substeps``, in order."""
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
    # error (in kg, and over its premise at the true payload), the true cut depth, the
    # elastic contact's |shear| <= 1 (its force within k_c b h, A58; 0 for the fade); with
    # diagnostics, the mismatch split into the soil torque's and the friction's part
    # (through the true D^-1) and the rest (payload and the rigid-body terms at the estimated state)
    depth = jnp.maximum(soil_mod.cut_depth(soil, tip_i),
                        soil_mod.cut_depth(soil, kin.tip_position(model.arm_nom, th_i)))  # true, estimated
    prem = jnp.stack([jnp.abs(th_i - y.q), jnp.abs(thd_i - y.qd),
                      payload_premise(model.bounds, i // spec.n_sub, y.payload, m_use),
                      jnp.broadcast_to(depth, (3,)), jnp.broadcast_to(jnp.linalg.norm(y.shear), (3,))])
    if spec.diagnostics:
        d_true = dyn.mass_matrix(arm, y.q, y.payload)
        qd_soil = model.ref.qd[i] if spec.soil_ff is SoilFeedforward.PLAN else thd_i  # as _ctc
        tl_hat = soil_mod.load_torque(model.arm_nom, model.ctrl.soil, th_i, qd_soil, model.ctrl.kc_nom)
        m_soil = dyn.solve3(d_true, tl - tl_hat)
        m_fric = dyn.solve3(d_true, dyn.friction(arm, y.qd) - dyn.friction(model.arm_nom, thd_i))
        prem = jnp.concatenate([prem, jnp.stack([jnp.abs(m_soil), jnp.abs(m_fric),
                                                 jnp.abs(mismatch - m_soil - m_fric), v_i, th_i - y.q, thd_i - y.qd])])
    return (eta, mismatch, jnp.maximum(a - qdd_range[0], qdd_range[1] - a),
            jnp.maximum(a + s_hat - qdd_range[0], qdd_range[1] - a - s_hat), tau, tl, a, e_i, tip_err_i, tube_r, prem)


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


def record(model, spec, tmpl, p, b_dt, arm, k, i0, y, y1, obs, x_true, meas: Measurement,
           post: est.Posterior, contained, margin, cmd: Command, s: Substeps, dis: eta_period.PeriodBound,
           cut_empty=False, rate=None):
    """The monitor over the period, and every per-step output (``Step``); eta and w are held
    against the period's Omega_eta ``dis`` as the estimator used it."""
    g, b = model.ctrl.gains, model.bounds
    da = cmd.da
    prem_peak = jnp.max(s.premise[:, :8], axis=0)
    x_next = jnp.stack([model.ref.q[i0 + spec.n_sub] - y1.q, model.ref.qd[i0 + spec.n_sub] - y1.qd], axis=-1)
    # the ratio to the edge on eta's side: lo < 0 < hi (Omega_eta contains 0, and a zero
    # edge would make the ratio meaningless: a where() guard here gave NaN gradients)
    # where the period's bound takes the soil estimate as a known shift (A71), eta + s against [lo, hi]
    eta_c = s.eta + jnp.where(dis.shifted, s.s_hat, 0.0)
    eta_ratio = jnp.max(jnp.maximum(eta_c / dis.hi, eta_c / dis.lo), axis=0)
    cost = jnp.einsum("ji,jil,jl->j", x_next, p, x_next) + g.r * da**2
    w_true = x_next - jnp.einsum("jab,jb->ja", model.est.phi, x_true) - cmd.c0 + model.est.gam * da[:, None]
    tip = kin.tip_position(arm, y.q)
    tip_des = kin.tip_position(model.arm_nom, model.ref.q[i0])
    finite = jnp.all(jnp.isfinite(y1.q)) & jnp.all(jnp.isfinite(y1.qd)) & jnp.all(jnp.abs(y1.q) < 1e3)
    mis_peak = jnp.max(s.mismatch_stages, 0)  # |a - qdd| at every integrator stage (A61)
    # what M' bounds: |a + s - qdd| where shifted (A71), which leaves |a - qdd| <= M (A63's premise) to check
    mis_used = jnp.where(dis.shifted, jnp.max(s.mismatch_shift, 0), mis_peak)
    mis_apri = jnp.where(dis.shifted, mis_peak / b.mismatch_bound[k], 0.0)
    # each stated premise's largest realised value over its bound, in records.PREMISES' order
    prem_ratios = jnp.stack([jnp.max(prem_peak[0] / b.premise_scale[0]),
                             jnp.max(prem_peak[1] / b.premise_scale[1]), prem_peak[2, 1],
                             prem_peak[3, 0] / b.depth_bound[k], jnp.max(jnp.max(jnp.abs(s.accel), 0) / b.accel_bound),
                             jnp.max(jnp.maximum(mis_used / dis.mismatch, mis_apri)), y1.payload / b.payload_cap])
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
        eta_in=eta_in(eta_c, dis.lo, dis.hi), eta_halfwidth=jnp.maximum(-dis.lo, dis.hi),
        w_in=disturbance_in(tmpl, dis.w_support, w_true, spec.containment_tol),
        eta_peak=jnp.max(jnp.abs(s.eta), 0), mismatch_peak=mis_peak,
        mismatch_in=(mis_used <= dis.mismatch) & ~(mis_apri > 1.0),
        accel_peak=jnp.max(jnp.abs(s.accel), 0),
        payload_err=y.payload - (obs[3] if spec.payload_estimate is PayloadEstimate.ESTIMATED
                                 else model.ref.payload[i0]),
        observer_peak=jnp.max(jnp.abs(s.eta - s.mismatch), 0), set_support=post.h, track_bound=post.track_bound,
        edot_halfwidth=post.edot_halfwidth, empty=post.empty | cut_empty, rate_interval=rate, finite=finite,
        noise_in=meas.noise_in, e_sub=s.e, tip_err_sub=s.tip_err, tip_err_peak=jnp.max(s.tip_err),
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
        torque_in=~jnp.any(jnp.abs(s.tau_cmd) > (model.ctrl.torque_limit + model.ctrl.torque_excess) * (1 + 1e-12),
                           axis=0),
        tau_cmd_peak=jnp.max(jnp.abs(s.tau_cmd), 0),
        e_cut_peak=jnp.max(jnp.where(cut[:, None], jnp.abs(s.e), 0.0), 0),
        tip_cut_peak=jnp.max(jnp.where(cut, s.tip_err, 0.0)), contour_cut_peak=jnp.max(jnp.where(cut, contour, 0.0)),
    )
    if spec.diagnostics:
        out.update(m_soil_peak=prem_peak[5], m_fric_peak=prem_peak[6], m_rest_peak=prem_peak[7],
                   edot_sub=s.premise[:, 8], eps_sub=s.premise[:, 9:11], tau_sub=s.tau, tau_load_sub=s.tau_load,
                   eta_sub=s.eta)
    return Step(**out)
