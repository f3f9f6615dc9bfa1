"""Gradient-based tuning of K_p, K_v, P and R (optax) through the whole closed loop.

Parametrisation keeps the constraints by construction: K_p = exp(.), K_v = exp(.),
R = exp(.), each joint's P = L L^T with L lower triangular and a positive diagonal;
the per-joint structure (diagonal gains, block-diagonal P) is kept. Every part of the
model that depends on the gains (the design model, Omega_eta's gain term, B_d Omega_eta)
is recomputed from them (``simulate.with_gains``), so the sets stay those of the loop.

The robust objective (docs/tuning.md) over a batch of training samples:
CVaR (mean of the worst quarter) of the smooth-max tracking error, of the smooth-max
guaranteed tracking bound, of the smooth-max digging error, plus penalties on peak
torque beyond realistic limits and on torque chatter (noise amplification).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from exjax import control as ctl
from exjax import simulate as sim
from exjax.config import EXCAVATOR_TORQUE_LIMITS, Config
from exjax.params import pytree_dataclass

TORQUE_LIMITS = EXCAVATOR_TORQUE_LIMITS  # the penalty's limits [N m] (docs/assumptions.md A49)
TARGET_DEG = (0.1, 0.2, 1.0)  # the paper's tracking figures: the scale of each joint's error
TARGET_DIG_M = 0.012


@pytree_dataclass
class TuneParams:
    log_kp: jnp.ndarray
    log_kv: jnp.ndarray
    log_l11: jnp.ndarray
    l21: jnp.ndarray
    log_l22: jnp.ndarray
    log_r: jnp.ndarray


def params_from_gains(g: ctl.Gains) -> TuneParams:
    l11 = jnp.sqrt(g.p11)
    l21 = g.p12 / l11
    l22 = jnp.sqrt(g.p22 - l21**2)
    return TuneParams(jnp.log(g.kp), jnp.log(g.kv), jnp.log(l11), l21, jnp.log(l22), jnp.log(g.r))


def gains_from_params(t: TuneParams) -> ctl.Gains:
    l11, l22 = jnp.exp(t.log_l11), jnp.exp(t.log_l22)
    return ctl.Gains(kp=jnp.exp(t.log_kp), kv=jnp.exp(t.log_kv), p11=l11**2, p12=l11 * t.l21,
                     p22=t.l21**2 + l22**2, r=jnp.exp(t.log_r))


@dataclasses.dataclass(frozen=True)
class Objective:
    temperature: float = 0.05  # smooth max over time: t * logsumexp(x / t), x ~ 1
    cvar_fraction: float = 0.25  # mean of this worst fraction of the samples
    w_track: float = 1.0
    w_bound: float = 0.5
    # The digging error's gradient through the full horizon is dominated by rough,
    # locally wrong-signed components (measured: ~1e3-1e4 times the tracking term's,
    # opposite to the secant slope); it is validated, not trained on, by default.
    w_dig: float = 0.0
    w_torque: float = 10.0
    w_chatter: float = 1e-3


def smooth_max(x, t, axis=None):
    return t * jax.scipy.special.logsumexp(x / t, axis=axis)


def cvar(x, fraction):
    k = max(1, int(np.ceil(fraction * x.shape[0])))
    return jnp.mean(jnp.sort(x)[-k:])


def loss_terms(model: sim.Model, cfg: Config, spec: sim.LoopSpec, params: TuneParams, batch: sim.Sample,
               obj: Objective = Objective()):
    """Dict of the objective's terms (each a scalar) and the total under 'loss'."""
    m = sim.with_gains(model, cfg, gains_from_params(params))
    out = jax.vmap(sim.rollout, (None, 0, None))(m, batch, spec)
    tgt = jnp.deg2rad(jnp.asarray(TARGET_DEG))
    t = obj.temperature
    track = smooth_max(jnp.abs(out.e) / tgt, t, axis=(1, 2))
    bound = smooth_max(out.track_bound / tgt, t, axis=(1, 2))
    dig = smooth_max(out.tip_err / TARGET_DIG_M, t, axis=1)
    lim = jnp.asarray(TORQUE_LIMITS)
    # the command, not the delivered torque: under saturation the latter never passes the limit
    over = jax.nn.relu(jnp.max(out.tau_cmd_peak, axis=1) / lim - 1.0)
    torque = jnp.mean(jnp.sum(over**2, axis=-1))
    chatter = jnp.mean(jnp.sum(out.tau_chatter / lim**2, axis=-1))
    terms = dict(track=cvar(track, obj.cvar_fraction), bound=cvar(bound, obj.cvar_fraction),
                 dig=cvar(dig, obj.cvar_fraction), torque=torque, chatter=chatter)
    terms["loss"] = (obj.w_track * terms["track"] + obj.w_bound * terms["bound"] + obj.w_dig * terms["dig"]
                     + obj.w_torque * terms["torque"] + obj.w_chatter * terms["chatter"])
    return terms


def make_step(model, cfg, spec, optimizer, obj: Objective = Objective()):
    """(step, init): a jitted optax step (params, opt_state, batch) -> (params, opt_state,
    terms, grads), ``terms`` and ``grads`` (the gradient before clipping) at the given
    params, and ``init(params)`` for its optimizer state.

    The gradient is clipped to global norm 10 first (``optax.clip_by_global_norm``):
    rare spikes from the long rollout would otherwise dominate Adam's scale estimate.
    """
    import optax

    optimizer = optax.chain(optax.clip_by_global_norm(10.0), optimizer)

    def loss(p, batch):
        terms = loss_terms(model, cfg, spec, p, batch, obj)
        return terms["loss"], terms

    @jax.jit
    def step(params, opt_state, batch):
        (_, terms), grads = jax.value_and_grad(loss, has_aux=True)(params, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, terms, grads

    return step, optimizer.init


def gains_to_json(g: ctl.Gains) -> dict:
    return {k: [float(v) for v in np.asarray(getattr(g, k))] for k in ("kp", "kv", "p11", "p12", "p22", "r")}
