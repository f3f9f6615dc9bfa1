"""The plant: the true arm cutting the true soil, integrated by RK4 at the substep rate.

The state is (q, qd, payload); torques are held over a substep; the soil's k_c and rho_s
are read along the cut at the tip's x (``soil.soil_profile_value``).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from exjax import dynamics as dyn
from exjax import kinematics as kin
from exjax import soil as soil_mod
from exjax.params import Arm, Soil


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


def step(arm: Arm, soil: Soil, knots_x, kc_k, rho_k, y: PlantState, tau, dt):
    """One substep under the torque tau: (y_next, (qdd, tau_L, tip) at the substep's start)."""
    def deriv(yy):
        d, qdd, tl, tip = plant_derivative(arm, soil, knots_x, kc_k, rho_k, yy, tau)
        return d, (qdd, tl, tip)

    return rk4_step(deriv, y, dt)
