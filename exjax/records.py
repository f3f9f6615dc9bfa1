"""What the loop's stages hand each other and what a rollout returns: the measurement,
the command, one period's substep arrays and the per-control-step outputs (``Step``)."""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

PREMISES = ("observer_angle", "observer_rate", "payload_error", "depth", "accel", "mismatch", "payload_cap")
"""The stated premises of ``Step.premise_ratios``, in order: the inner observer's angle and
rate error, the payload error, the cut depth (the envelope's), |a|, |a - qdd| and the payload
under the |D^-1| grid's cap; each the largest realised value over its bound."""


class Measurement(NamedTuple):
    q_meas: jnp.ndarray  # (3,) the angle the estimator sees (the period's first noisy sample)
    e_meas: jnp.ndarray  # (3,) q_des - q_meas
    lo: jnp.ndarray  # (3,) the strip of e consistent with it, outward-rounded
    hi: jnp.ndarray
    qd_fd: jnp.ndarray  # (3,) finite-difference rate (the pd baseline's estimate)
    noise_in: jnp.ndarray  # () every noise value of the period inside its bound (the strip's premise)


class Command(NamedTuple):
    da: jnp.ndarray  # (3,) delta_a
    cost_bound: jnp.ndarray  # (3,) the guaranteed cost bound (nan without sets)
    h_next: jnp.ndarray  # (3, M) the prediction for the next control step
    c0: jnp.ndarray  # (3, 2) the design model's known input
    acc: jnp.ndarray  # (3,) the outer loop's commanded acceleration (single-rate)
    tau0: jnp.ndarray  # (3,) the torque held over the period (single-rate, pd), saturated
    tau0_cmd: jnp.ndarray  # (3,) the same before saturation


class Substeps(NamedTuple):
    """Per-substep arrays of one period (leading axis n_sub)."""
    eta: jnp.ndarray
    mismatch: jnp.ndarray  # a - qdd at the substep's start
    mismatch_stages: jnp.ndarray  # the largest |a - qdd| over the integrator's stages (A61's premise)
    # (n_sub, 3) the largest |a + s - qdd| over the integrator's stages (A71's premise; s = 0 without it)
    mismatch_shift: jnp.ndarray
    tau: jnp.ndarray
    tau_load: jnp.ndarray
    accel: jnp.ndarray
    e: jnp.ndarray
    tip_err: jnp.ndarray
    tube: jnp.ndarray  # (n_sub, 2, 3) |e|, |e_dot| over the a-priori tube
    premise: jnp.ndarray  # (n_sub, P, 3) the premises' realised values (and diagnostics)
    tau_cmd: jnp.ndarray  # (n_sub, 3) the commanded torque before saturation
    tip_vec: jnp.ndarray  # (n_sub, 2) the tip error tip - tip_des [m]
    # (n_sub, 3) ground - teeth height [m]: A63's bound for the true state, the estimate's, the true (inf: none)
    depths: jnp.ndarray
    m_use: jnp.ndarray  # (n_sub,) the payload the controller's model took [kg] (A70)
    s_hat: jnp.ndarray  # (n_sub, 3) the soil estimate's acceleration s = D_h^-1 tl^ (A71; 0 without soil_shift)


class Step(NamedTuple):
    """The per-control-step outputs of ``rollout`` (under ``lax.scan`` every field gains a
    leading axis n_steps; under vmap, the batch before it). The last eight are None unless
    ``spec.diagnostics``. ``as_arrays`` gives them as a dict of NumPy arrays."""
    t: jnp.ndarray  # () time of the control step [s]
    q: jnp.ndarray  # (3,) true joint angles at the step [rad]
    qd: jnp.ndarray  # (3,) true joint rates [rad/s]
    q_des: jnp.ndarray  # (3,) planned angles [rad]
    q_meas: jnp.ndarray  # (3,) measured angles (the period's first noisy sample) [rad]
    tau: jnp.ndarray  # (3,) torque at the period's first substep [N m]
    tau_peak: jnp.ndarray  # (3,) largest |torque| over the period's substeps [N m]
    tau_chatter: jnp.ndarray  # (3,) sum of squared substep-to-substep torque changes [N^2 m^2]
    payload_hat: jnp.ndarray  # () the inner loop's payload estimate at the period's end [kg]
    tau_load: jnp.ndarray  # (3,) soil load torque at the first substep [N m]
    depth: jnp.ndarray  # () cut depth of the true tip [m]
    payload: jnp.ndarray  # () true payload [kg]
    tip: jnp.ndarray  # (2,) true tip position [m]
    tip_des: jnp.ndarray  # (2,) planned tip position [m]
    tip_err: jnp.ndarray  # () |tip - tip_des| at the step [m]
    e: jnp.ndarray  # (3,) true tracking error q_des - q [rad]
    e_dot: jnp.ndarray  # (3,) its rate [rad/s]
    x_hat: jnp.ndarray  # (3, 2) the estimator's point estimate of (e, e_dot)
    delta_a: jnp.ndarray  # (3,) the outer correction [rad/s^2]
    cost_bound: jnp.ndarray  # (3,) the guaranteed cost bound (nan without sets)
    cost: jnp.ndarray  # (3,) the realised cost of the step
    cost_floor: jnp.ndarray  # (3,) the least bound any interval Omega_eta holding 0 and the realised eta gives
    contained: jnp.ndarray  # (3,) the true state inside Omega_r
    eta_in: jnp.ndarray  # (3,) every substep's eta inside the period's Omega_eta (as the estimator used it, A60)
    eta_halfwidth: jnp.ndarray  # (3,) that Omega_eta's half-width [rad/s^2]
    w_in: jnp.ndarray  # (3,) the period's exact disturbance w_k inside B_d Omega_eta
    eta_peak: jnp.ndarray  # (3,) largest |eta| over the substeps [rad/s^2]
    mismatch_peak: jnp.ndarray  # (3,) largest |a - qdd| over the substeps' integrator stages [rad/s^2]
    # (3,) mismatch_peak inside the period's bound M' (A60; the a-priori M where none); where the bound
    # is shifted (A71), |a + s - qdd| inside M' and mismatch_peak inside the a-priori M
    mismatch_in: jnp.ndarray
    accel_peak: jnp.ndarray  # (3,) largest |a| commanded [rad/s^2]
    payload_err: jnp.ndarray  # () true payload minus the controller's [kg]
    observer_peak: jnp.ndarray  # (3,) largest |Kp eps0 + Kv eps1| (the inner observer's part of eta) [rad/s^2]
    set_support: jnp.ndarray  # (3, M) support values of Omega_r
    track_bound: jnp.ndarray  # (3,) the posterior set's bound on |e| [rad]
    edot_halfwidth: jnp.ndarray  # (3,) Omega_r's e_dot half-width [rad/s]
    # (2, 3) [lo; hi] of e_dot at step k + 1 from the period's 1 ms samples (A61; +-inf: none) [rad/s]
    rate_interval: jnp.ndarray
    # (3,) Omega_r empty, or the e_dot cut of the prediction for k + 1 (A61): data contradicting the bounds
    empty: jnp.ndarray
    finite: jnp.ndarray  # () the state finite and |q| < 1e3
    noise_in: jnp.ndarray  # () every noise value of the period inside its bound
    e_sub: jnp.ndarray  # (n_sub, 3) e at every substep [rad]
    tip_err_sub: jnp.ndarray  # (n_sub,) tip error at every substep [m]
    tip_err_peak: jnp.ndarray  # () its period peak [m]
    e_peak: jnp.ndarray  # (3,) period peak of |e| over the substeps and the period's end [rad]
    margin: jnp.ndarray  # (3,) signed containment margin over the strip's half-width (below 0: lost)
    eta_ratio: jnp.ndarray  # (3,) largest eta over its bound's edge on its side (above 1: outside)
    tube_ratio: jnp.ndarray  # (2, 3) largest |e|, |e_dot| over the a-priori tube (above 1: outside; 0 where none)
    eps_peak: jnp.ndarray  # (2, 3) largest inner-observer error |th - q|, |thd - qd| over the substeps
    payload_err_peak: jnp.ndarray  # () largest payload error over the substeps [kg]
    payload_err_ratio: jnp.ndarray  # () largest payload error over its premise at any substep (> 1: broken; A54, A68)
    depth_peak: jnp.ndarray  # () deepest cut of the true and the estimated tip over the substeps [m]
    depth_in: jnp.ndarray  # () depth_peak within the envelope's depth
    contact_in: jnp.ndarray  # () the elastic contact's |shear| <= 1 at every substep (force <= k_c b h, A58)
    payload_in: jnp.ndarray  # () the payload inside the |D^-1| grid's cap
    premise_ratio: jnp.ndarray  # () the largest realised value over its stated premise (above 1: broke)
    premise_ratios: jnp.ndarray  # (7,) each premise's ratio, in PREMISES' order (premise_ratio: their max)
    da_in: jnp.ndarray  # (3,) |delta_a| inside the bound the tube rests on
    observer_ratio: jnp.ndarray  # (3,) the observer's part over its noise-only l1 bound
    torque_in: jnp.ndarray  # (3,) no substep's command beyond limit + stated excess (Omega_eta's premise)
    tau_cmd_peak: jnp.ndarray  # (3,) largest |commanded torque| before saturation [N m]
    # the paper's metrics (A50): over the substeps where the plan's teeth are in the soil
    e_cut_peak: jnp.ndarray  # (3,) largest |e| [rad]
    tip_cut_peak: jnp.ndarray  # () largest |tip - tip_des| [m]
    contour_cut_peak: jnp.ndarray  # () largest distance of the tip from the planned path, normal to it [m]
    m_soil_peak: jnp.ndarray | None = None  # (3,) diagnostics: the soil torque's part of a - qdd (true D^-1) [rad/s^2]
    m_fric_peak: jnp.ndarray | None = None  # (3,) diagnostics: the friction's part [rad/s^2]
    m_rest_peak: jnp.ndarray | None = None  # (3,) diagnostics: the rest (payload, rigid body) [rad/s^2]
    edot_sub: jnp.ndarray | None = None  # (n_sub, 3) diagnostics: e_dot at every substep [rad/s]
    eps_sub: jnp.ndarray | None = None  # (n_sub, 2, 3) diagnostics: the observer's corrected error
    tau_sub: jnp.ndarray | None = None  # (n_sub, 3) diagnostics: torque at every substep [N m]
    tau_load_sub: jnp.ndarray | None = None  # (n_sub, 3) diagnostics: soil load torque at every substep [N m]
    eta_sub: jnp.ndarray | None = None  # (n_sub, 3) diagnostics: eta at every substep [rad/s^2]



def as_arrays(out: Step) -> dict:
    """{field: NumPy array} of a rollout's outputs, the fields that are None left out."""
    import numpy as np

    return {k: np.asarray(v) for k, v in out._asdict().items() if v is not None}
