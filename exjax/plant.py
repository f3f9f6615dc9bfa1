"""The plant: the true arm cutting the true soil, integrated at the substep rate (RK4 unless
the spec names another integrator, ``INTEGRATORS``).

The state is (q, qd, payload, cut front); torques are held over a substep; the soil's k_c and rho_s
are read along the cut at the tip's x (``soil.soil_profile_value``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import soil as soil_mod
from exjax.config import Integrator, PayloadModel, SoilContact
from exjax.params import Arm, Soil


class PlantState(NamedTuple):
    q: jnp.ndarray
    qd: jnp.ndarray
    payload: jnp.ndarray  # () soil in the bucket [kg]
    front: jnp.ndarray  # () the cut front: the smallest x the teeth have cut to [m] (A55)
    shear: jnp.ndarray  # (2,) the elastic contact's tangential force over k_c b h (A58; 0 for FADE)


def plant_derivative(arm: Arm, soil: Soil, knots_x, kc_k, rho_k, y: PlantState, tau,
                     payload_model: PayloadModel = PayloadModel.FRONT, contact: SoilContact = SoilContact.FADE):
    """(d/dt of the plant state, qdd, tau_L) with soil properties read at the tip's x."""
    tip = kin.tip_position(arm, y.q)
    jac = kin.tip_jacobian(arm, y.q)
    v = jac @ y.qd
    kc, rho = soil_mod.soil_profile_value(knots_x, jnp.stack([kc_k, rho_k], axis=-1), tip[0])
    if contact is SoilContact.ELASTIC:
        force, dshear = soil_mod.elastic_force(soil, tip, y.shear, kc), soil_mod.shear_rate(soil, v, y.shear)
    else:
        force, dshear = soil_mod.soil_force(soil, tip, v, kc), jnp.zeros_like(y.shear)
    tl = -jac.T @ force
    qdd = dyn.forward_dynamics(arm, y.q, y.qd, tau, tl, y.payload)
    dm, dfront = soil_mod.payload_rates(soil, tip, v, rho, y.front, y.payload, payload_model)
    return PlantState(y.qd, qdd, dm, dfront, dshear), qdd, tl, tip


def _axpy(y, k, c):
    return jax.tree_util.tree_map(lambda u, w: u + c * w, y, k)


def rk4_step(fun, y, dt):
    """Classical RK4 for a pytree state; returns (y_next, every stage's aux in order)."""
    k1, a1 = fun(y)
    k2, a2 = fun(_axpy(y, k1, dt / 2))
    k3, a3 = fun(_axpy(y, k2, dt / 2))
    k4, a4 = fun(_axpy(y, k3, dt))
    y_next = jax.tree_util.tree_map(lambda u, a, b, c, d: u + dt / 6 * (a + 2 * b + 2 * c + d), y, k1, k2, k3, k4)
    return y_next, (a1, a2, a3, a4)


def heun_step(fun, y, dt):
    """Heun's RK2 (explicit trapezoid); returns (y_next, every stage's aux)."""
    k1, a1 = fun(y)
    k2, a2 = fun(_axpy(y, k1, dt))
    return jax.tree_util.tree_map(lambda u, a, b: u + dt / 2 * (a + b), y, k1, k2), (a1, a2)


def midpoint_step(fun, y, dt):
    """The explicit midpoint RK2; returns (y_next, every stage's aux)."""
    k1, a1 = fun(y)
    k2, a2 = fun(_axpy(y, k1, dt / 2))
    return _axpy(y, k2, dt), (a1, a2)


def ralston3_step(fun, y, dt):
    """Ralston's third-order RK (stages at 0, dt/2, 3 dt/4; weights 2/9, 3/9, 4/9): the
    third-order method of least truncation-error bound; every weight b_i a_ij >= 0, so its
    position and rate increments are averages of stage accelerations (A61). Returns (y_next,
    every stage's aux)."""
    k1, a1 = fun(y)
    k2, a2 = fun(_axpy(y, k1, dt / 2))
    k3, a3 = fun(_axpy(y, k2, 3 * dt / 4))
    return jax.tree_util.tree_map(lambda u, a, b, c: u + dt / 9 * (2 * a + 3 * b + 4 * c), y, k1, k2, k3), (a1, a2, a3)


def symplectic_euler_step(fun, y: PlantState, dt):
    """Semi-implicit Euler: qd from qdd at the start, q from the new qd (one derivative);
    returns (y_next, (its one stage's aux,))."""
    k1, aux = fun(y)
    qd1 = y.qd + dt * k1.qd
    return PlantState(y.q + dt * qd1, qd1, y.payload + dt * k1.payload, y.front + dt * k1.front,
                      y.shear + dt * k1.shear), (aux,)


INTEGRATORS = {Integrator.RK4: rk4_step, Integrator.HEUN: heun_step, Integrator.MIDPOINT: midpoint_step,
               Integrator.RALSTON3: ralston3_step,
               Integrator.SYMPLECTIC_EULER: symplectic_euler_step}
"""Each integrator's one-step map ``(fun, y, dt) -> (y_next, (aux of each stage, the first first))``."""


def step(arm: Arm, soil: Soil, knots_x, kc_k, rho_k, y: PlantState, tau, dt,
         integrator: Integrator = Integrator.RK4, n_inner: int = 1,
         payload_model: PayloadModel = PayloadModel.FRONT, contact: SoilContact = SoilContact.FADE):
    """One substep under the torque tau held over dt, as ``n_inner`` steps of ``integrator``:
    (y_next, (qdd, tau_L, tip) at the substep's start and qdd's (2, 3) elementwise lowest and
    highest over every stage of every step: the monitor holds |a - qdd| <= M at all of them, A61)."""
    def deriv(yy):
        d, qdd, tl, tip = plant_derivative(arm, soil, knots_x, kc_k, rho_k, yy, tau, payload_model, contact)
        return d, (qdd, tl, tip)

    def one(yy, h):
        y1, stages = INTEGRATORS[integrator](deriv, yy, h)
        qdds = jnp.stack([st[0] for st in stages])
        return y1, stages[0], jnp.stack([jnp.min(qdds, 0), jnp.max(qdds, 0)])

    if n_inner == 1:
        y1, aux, qdd_range = one(y, dt)
        return y1, (*aux, qdd_range)
    # the finer steps of a reference run, as one loop (one copy of the integrator in the
    # program: the fine-step program compiled 1.8 s faster, 14.3 -> 12.5 s); the aux is the
    # first step's, at the substep's start, the range over every step's stages
    aux0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(lambda yy: deriv(yy)[1], y))
    range0 = jnp.stack([jnp.full_like(y.qd, jnp.inf), jnp.full_like(y.qd, -jnp.inf)])

    def fine(i, carry):
        y1, aux1, r1 = one(carry[0], dt / n_inner)
        aux = jax.tree_util.tree_map(lambda new, old: jnp.where(i == 0, new, old), aux1, carry[1])
        return y1, aux, jnp.stack([jnp.minimum(r1[0], carry[2][0]), jnp.maximum(r1[1], carry[2][1])])

    y1, aux, qdd_range = jax.lax.fori_loop(0, n_inner, fine, (y, aux0, range0))
    return y1, (*aux, qdd_range)


def initial_state(arm: Arm, q, qd) -> PlantState:
    """The state at t = 0: an empty bucket, the cut front at the teeth, no elastic shear."""
    return PlantState(q, qd, jnp.zeros((), q.dtype), kin.tip_position(arm, q)[0], jnp.zeros(2, q.dtype))
