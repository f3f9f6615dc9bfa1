"""The data of a rollout, by what each part is: ``LoopSpec`` (the static part: anything
that changes the program; a model keeps the one it was built for as ``Model.spec``),
``Model`` (the traced model of one study: the plant's truth, the plan, the controller's
beliefs, the estimator's data and the bounds the monitor checks) and ``Sample`` (one
realisation of the uncertainty). ``exjax.build`` makes a Model from a
Config; ``exjax.loop.rollout`` runs one."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from exjax import control as ctl
from exjax import observer as obs_mod
from exjax import eta_period
from exjax.config import Config, Controller, Integrator, PayloadEstimate, PayloadModel, SoilContact, SoilFeedforward
from exjax.params import Arm, Soil, pytree_dataclass


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """Static part of a rollout: anything that changes the program (recompiles)."""

    controller: Controller = Controller.PAPER
    two_rate: bool = False
    n_steps: int = 100
    n_sub: int = 10
    ts: float = 0.1
    containment_tol: float = 1e-9  # [rad] of the R-function: round-off allowance only
    remat: bool = False  # recompute each period's substeps in the backward pass (tuning)
    payload_estimate: PayloadEstimate = PayloadEstimate.PLAN  # ESTIMATED: two-rate, along the observer's path
    diagnostics: bool = False  # also split the realised mismatch into its ingredients (slower)
    integrator: Integrator = Integrator.RK4  # the plant's, over one substep
    plant_steps: int = 1  # integrator steps per substep (> 1: a fine-step reference)
    soil_ff: SoilFeedforward = SoilFeedforward.ESTIMATED  # direction of the CTC's soil-force estimate
    payload_model: PayloadModel = PayloadModel.FRONT  # how soil enters the bucket (plant and estimate, A55)
    soil_contact: SoilContact = SoilContact.FADE  # how the plant's cutting force follows the teeth (A58)
    rate_strip: bool = False  # cut each prediction by the e_dot interval of the period's 1 ms samples (A61)
    sample_slabs: bool = False  # and by one slab per chosen sample (A62)
    depth_samples: bool = False  # the period's soil part from its samples' and estimate's depths (A63; = rate_strip)
    soil_shift: bool = False  # the period's bound takes the soil estimate as a known shift (A71)


MODEL_FIELDS = ("controller", "two_rate", "n_sub", "ts", "payload_model")
"""The LoopSpec fields a model is built for (``Model.spec``): the plan's grid (n_sub, ts), the
design model and the single-rate shift (two_rate), the plan's payload (payload_model) and the
tube, whose delta_a bound is 0 for ctc and absent for pd (controller). A rollout's spec must
agree with its model's on these; the others (the horizon up to the model's, the integrator,
diagnostics, remat, the soil force's direction, the payload estimate, the contact, the cuts of
A61-A63) are the loop's, and every premise they rest on is checked as it runs."""


def disagreement(built: LoopSpec, spec: LoopSpec) -> list[str]:
    """The model-defining fields on which ``spec`` differs from the spec a model was built with."""
    def shown(v):
        return repr(getattr(v, "value", v))  # an enum by its config value

    return [f"{f} {shown(getattr(spec, f))} (the model's: {shown(getattr(built, f))})" for f in MODEL_FIELDS
            if getattr(spec, f) != getattr(built, f)]


@pytree_dataclass
class Reference:
    """The plan, on the substep grid (n_steps * n_sub + 1 points) unless said otherwise."""

    q: jnp.ndarray  # (n_grid, 3) desired angles [rad]
    qd: jnp.ndarray  # (n_grid, 3) [rad/s]
    qdd: jnp.ndarray  # (n_grid, 3) [rad/s^2]
    tip: jnp.ndarray  # (n_grid, 2) desired tip position [m]
    payload: jnp.ndarray  # (n_grid,) payload swept along the plan (the controller's estimate, plan mode) [kg]
    tip_normal: jnp.ndarray  # (n_grid, 2) unit normal of the planned tip path (0 where the plan's tip is still)
    in_cut: jnp.ndarray  # (n_grid,) the plan's teeth in the soil (planned cut depth > 1 mm)
    d_shift: jnp.ndarray  # (n_steps, 3, 2) known desired-path term of the single-rate model


@pytree_dataclass
class ControllerModel:
    """What the controller believes and its parameters."""

    soil: Soil  # its soil model (its own force-fade speed, comp_speed_eps)
    gains: ctl.Gains
    noise: jnp.ndarray  # (3,) half-width of the angle noise it assumes [rad]
    kc_nom: jnp.ndarray  # () nominal k_c [N/m^2]
    rho_nom: jnp.ndarray  # () nominal soil density [kg/m^3]
    pd_kp: jnp.ndarray  # (3,) torque gains of the PD baseline [N m/rad]
    pd_kd: jnp.ndarray  # (3,) [N m s/rad]
    obs_alpha: jnp.ndarray  # (3,) the inner alpha-beta observer's gains
    obs_beta: jnp.ndarray
    torque_limit: jnp.ndarray  # (3,) [N m]
    torque_excess: jnp.ndarray  # (3,) the stated bound on |command| - limit that Omega_eta covers [N m]
    da_limit: jnp.ndarray  # () |delta_a| limit [rad/s^2]


@pytree_dataclass
class EstimatorModel:
    """The information-set estimator's data: the design model and the template."""

    phi: jnp.ndarray  # (3, 2, 2) design-model state matrix per joint
    gam: jnp.ndarray  # (3, 2) design-model input vector per joint
    w_support: jnp.ndarray  # (n_steps, 3, M) supports of B_d Omega_eta
    init_support: jnp.ndarray  # (3, M) initial information set
    normals: jnp.ndarray  # (M, 2) template
    vertex_maps: jnp.ndarray  # (M, 2, 2)


@pytree_dataclass
class Bounds:
    """Omega_eta, the a-priori tube and the premises the monitor checks them against."""

    eta_lo: jnp.ndarray  # (n_steps, 3) Omega_eta per period [rad/s^2]
    eta_hi: jnp.ndarray
    eta_lo_base: jnp.ndarray  # (n_steps, 3) the same before the gain-dependent inflation
    eta_hi_base: jnp.ndarray
    dinv_abs: jnp.ndarray  # (n_steps, 3, 3) bound on |D^-1| elementwise (derived method)
    mismatch_bound: jnp.ndarray  # (n_steps, 3) bound on |a - qdd| the method assumes (diagnostic)
    obs_resp: obs_mod.Responses  # impulse responses of the inner observer's error (derived)
    eps0: jnp.ndarray  # (3, 2) bound on the observer's first predicted error
    observer_noise_bound: jnp.ndarray  # (3,) l1 bound of |Kp eps0 + Kv eps1| from the angle noise alone
    free_space: jnp.ndarray  # (n_steps,) 1 in the periods from 1 s to the plan's first soil contact, else 0
    tube_e: jnp.ndarray  # (n_grid, 3) a-priori bound on |e| at every substep [rad] (inf: none)
    tube_edot: jnp.ndarray  # (n_grid, 3) the same for |e_dot| [rad/s]
    da_bound: jnp.ndarray  # (n_steps, 3) bound on |delta_a| the tube rests on [rad/s^2] (inf: none)
    depth_bound: jnp.ndarray  # (n_steps,) cut depth the envelope assumes per period [m] (inf: none)
    payload_cap: jnp.ndarray  # () heaviest payload the |D^-1| bound covers [kg] (inf: none)
    premise_scale: jnp.ndarray  # (2, 3) stated observer-error bounds (structured) [rad, rad/s] (inf: none)
    payload_error: jnp.ndarray  # (n_steps,) stated payload-error bound per period [kg] (inf: none; A54)
    payload_error_affine: jnp.ndarray  # (2,) (c, d): and |dm| <= c x the true payload + d [-, kg] ((0, inf): none; A68)
    accel_bound: jnp.ndarray  # (3,) stated |a| bound [rad/s^2] (inf: none)
    # the estimator's M from the period's commanded |a| (A60): min(M, post_const + post_gain @ alpha)
    post_gain: jnp.ndarray  # (n_steps, 3, 3) [1] (0 where the method has none)
    post_const: jnp.ndarray  # (n_steps, 3) [rad/s^2] (inf where the method has none)
    post_soil: jnp.ndarray  # (n_steps, 2, 3) the soil part per metre of true, estimated depth (A63; 0: none)
    post_payload: eta_period.PayloadCells  # the payload part of post_gain, post_const per cell (A70; 0: none)


@pytree_dataclass
class Model:
    """Traced static model of one study, by what each part is: the plant's truth and the
    sampler's (here), the plan (``ref``), the controller's beliefs (``ctrl``), the estimator's
    data (``est``), the bounds the monitor checks (``bounds``), all arrays, and its static part,
    the loop it was built for (``spec``: part of the pytree's structure, not a leaf)."""

    arm_nom: Arm  # the nominal arm (the plant's is it scaled by the sample's mass_scale)
    soil: Soil  # the plant's soil (the sample gives k_c, rho_s along the cut)
    knots_x: jnp.ndarray  # (K,) soil profile knots along x [m]
    noise_true: jnp.ndarray  # (3,) half-width of the noise sampled (wider to break the assumption)
    ref: Reference
    ctrl: ControllerModel
    est: EstimatorModel
    bounds: Bounds
    spec: LoopSpec | None = dataclasses.field(default=None, metadata=dict(static=True))  # the loop it was built for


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
    contact_length: jnp.ndarray  # () the plant's elastic-contact length [m] (A58, A59; unused by the fade)


def spec_of(cfg: Config) -> LoopSpec:
    return LoopSpec(controller=Controller(cfg.controller), two_rate=cfg.structure == "two_rate",
                    n_steps=cfg.n_steps, n_sub=cfg.n_sub, ts=cfg.ts,
                    payload_estimate=PayloadEstimate(cfg.payload_estimate), integrator=Integrator(cfg.integrator),
                    plant_steps=cfg.plant_steps, soil_ff=SoilFeedforward(cfg.soil_ff),
                    payload_model=PayloadModel(cfg.payload_model), soil_contact=SoilContact(cfg.soil_contact),
                    rate_strip=cfg.rate_strip, sample_slabs=cfg.sample_slabs, depth_samples=cfg.rate_strip,
                    soil_shift=cfg.soil_shift)
