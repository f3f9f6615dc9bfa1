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
from exjax.config import Integrator, PayloadModel
from exjax.params import Arm, Soil


class PlantState(NamedTuple):
    q: jnp.ndarray
    qd: jnp.ndarray
    payload: jnp.ndarray  # () soil in the bucket [kg]
    front: jnp.ndarray  # () the cut front: the smallest x the teeth have cut to [m] (A55)


def plant_derivative(arm: Arm, soil: Soil, knots_x, kc_k, rho_k, y: PlantState, tau,
                     payload_model: PayloadModel = PayloadModel.FRONT, with_soil_force: bool = True):
    """(d/dt of the plant state, qdd, tau_L) with soil properties read at the tip's x
    (``with_soil_force=False``: the cutting force left out, for the split integrator)."""
    tip = kin.tip_position(arm, y.q)
    jac = kin.tip_jacobian(arm, y.q)
    v = jac @ y.qd
    kc, rho = soil_mod.soil_profile_value(knots_x, jnp.stack([kc_k, rho_k], axis=-1), tip[0])
    tl = -jac.T @ soil_mod.soil_force(soil, tip, v, kc) if with_soil_force else jnp.zeros_like(y.q)
    qdd = dyn.forward_dynamics(arm, y.q, y.qd, tau, tl, y.payload)
    dm, dfront = soil_mod.payload_rates(soil, tip, v, rho, y.front, y.payload, payload_model)
    return PlantState(y.qd, qdd, dm, dfront), qdd, tl, tip


def rk4_step(fun, y, dt):
    """Classical RK4 for a pytree state; returns (y_next, aux of the first stage)."""
    k1, aux = fun(y)
    add = lambda a, b, c: jax.tree_util.tree_map(lambda u, w: u + c * w, a, b)  # noqa: E731
    k2, _ = fun(add(y, k1, dt / 2))
    k3, _ = fun(add(y, k2, dt / 2))
    k4, _ = fun(add(y, k3, dt))
    y_next = jax.tree_util.tree_map(lambda u, a, b, c, d: u + dt / 6 * (a + 2 * b + 2 * c + d), y, k1, k2, k3, k4)
    return y_next, aux


def _axpy(y, k, c):
    return jax.tree_util.tree_map(lambda u, w: u + c * w, y, k)


def heun_step(fun, y, dt):
    """Heun's RK2 (explicit trapezoid); returns (y_next, aux of the first stage)."""
    k1, aux = fun(y)
    k2, _ = fun(_axpy(y, k1, dt))
    return jax.tree_util.tree_map(lambda u, a, b: u + dt / 2 * (a + b), y, k1, k2), aux


def midpoint_step(fun, y, dt):
    """The explicit midpoint RK2; returns (y_next, aux of the first stage)."""
    k1, aux = fun(y)
    k2, _ = fun(_axpy(y, k1, dt / 2))
    return _axpy(y, k2, dt), aux


def symplectic_euler_step(fun, y: PlantState, dt):
    """Semi-implicit Euler: qd from qdd at the start, q from the new qd (one derivative)."""
    k1, aux = fun(y)
    qd1 = y.qd + dt * k1.qd
    return PlantState(y.q + dt * qd1, qd1, y.payload + dt * k1.payload, y.front + dt * k1.front), aux


def soil_impulse_implicit(arm: Arm, soil: Soil, knots_x, kc_k, y: PlantState, h, iters: int = 30):
    """The cutting force alone over h, pose and payload frozen, by backward Euler: y with qd
    after the impulse. In tip space the force is -c(|u|) (I + psi R) u (``soil.soil_force``),
    c = k_c b h_cut / sqrt(|u|^2 + eps^2); the end velocity solves
    u+ = (I + h c(|u+|) W (I + psi R))^-1 u, W = J D^-1 J^T, a scalar equation in s = |u+|
    solved by bisection on [0, |u|] (the impulse does not speed the tip up)."""
    tip = kin.tip_position(arm, y.q)
    jac = kin.tip_jacobian(arm, y.q)
    kc = soil_mod.soil_profile_value(knots_x, kc_k, tip[0])
    ft = kc * soil.width * soil_mod.cut_depth(soil, tip)
    d = dyn.mass_matrix(arm, y.q, y.payload)
    dinv_jt = jnp.stack([dyn.solve3(d, jac[0]), dyn.solve3(d, jac[1])], axis=-1)  # (3, 2) D^-1 J^T
    a = jnp.eye(2) + soil.psi * jnp.array([[0.0, -1.0], [1.0, 0.0]])  # I + psi R
    m = jac @ dinv_jt @ a
    u = jac @ y.qd
    eps2 = soil.speed_eps ** 2

    def end_velocity(s):
        b = jnp.eye(2) + h * ft / jnp.sqrt(s * s + eps2) * m
        det = b[0, 0] * b[1, 1] - b[0, 1] * b[1, 0]
        return jnp.stack([b[1, 1] * u[0] - b[0, 1] * u[1], b[0, 0] * u[1] - b[1, 0] * u[0]]) / det

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        above = mid > jnp.linalg.norm(end_velocity(mid))
        return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

    speed = jnp.linalg.norm(u)
    lo, hi = jax.lax.fori_loop(0, iters, bisect, (jnp.zeros_like(speed), speed))
    u_end = end_velocity(0.5 * (lo + hi))
    impulse = -h * ft / jnp.sqrt(jnp.sum(u_end ** 2) + eps2) * (a @ u_end)  # tip space [N s]
    return y._replace(qd=y.qd + dinv_jt @ impulse)


def rk4_split_step(fun, y, dt, soil_half):
    """Strang splitting: half the cutting force's impulse implicitly (``soil_impulse_implicit``),
    RK4 over dt for the rest, the other half. The force's fade over ``speed_eps`` is a damping
    of about k_c b h / eps at rest, 30x beyond RK4's stability at 1 ms in the cut."""
    y1, _ = rk4_step(fun, soil_half(y), dt)
    return soil_half(y1)


def soil_rate_jacobian(arm: Arm, soil: Soil, knots_x, kc_k, y: PlantState):
    """(3, 3) d qdd / d qd of the cutting force alone, D^-1 J^T (dF/du) J, u = J qd the tip's
    velocity: the stiff part of the plant (``soil.soil_force`` fades over ``speed_eps``, a
    damping of k_c b h / eps at rest, about 3e4 1/s at the teeth in the cut)."""
    tip = kin.tip_position(arm, y.q)
    jac = kin.tip_jacobian(arm, y.q)
    ft = soil_mod.soil_profile_value(knots_x, kc_k, tip[0]) * soil.width * soil_mod.cut_depth(soil, tip)
    u = jac @ y.qd
    r2 = u @ u + soil.speed_eps ** 2
    a = jnp.eye(2) + soil.psi * jnp.array([[0.0, -1.0], [1.0, 0.0]])  # F = -ft (I + psi R) u / sqrt(r2)
    df_du = -ft / jnp.sqrt(r2) * a + ft / r2 ** 1.5 * jnp.outer(a @ u, u)
    d = dyn.mass_matrix(arm, y.q, y.payload)
    g = jac.T @ df_du @ jac  # (3, 3)
    return jnp.stack([dyn.solve3(d, g[:, j]) for j in range(3)], axis=-1)


ROS2_GAMMA = 1.0 + 2.0 ** -0.5


def ros2_step(fun, y: PlantState, dt, stiff):
    """The L-stable two-stage Rosenbrock-W method ROS2 (Verwer et al. 1999), order 2 whatever
    the Jacobian: the qd block of ``stiff(y)`` (the cutting force's d qdd / d qd), identity
    elsewhere. Two derivatives per step; returns (y_next, aux of the first stage)."""
    w = jnp.eye(3) - ROS2_GAMMA * dt * stiff(y)

    def solve(k: PlantState):
        return k._replace(qd=dyn.solve3(w, k.qd))

    k1, aux = fun(y)
    k1 = solve(k1)
    f2, _ = fun(_axpy(y, k1, dt))
    k2 = solve(jax.tree_util.tree_map(lambda a, b: a - 2.0 * b, f2, k1))
    return jax.tree_util.tree_map(lambda u, a, b: u + dt * (1.5 * a + 0.5 * b), y, k1, k2), aux


INTEGRATORS = {Integrator.RK4: rk4_step, Integrator.HEUN: heun_step, Integrator.MIDPOINT: midpoint_step,
               Integrator.SYMPLECTIC_EULER: symplectic_euler_step}
"""Each integrator's one-step map ``(fun, y, dt) -> (y_next, aux of the first stage)``."""


def step(arm: Arm, soil: Soil, knots_x, kc_k, rho_k, y: PlantState, tau, dt,
         integrator: Integrator = Integrator.RK4, n_inner: int = 1,
         payload_model: PayloadModel = PayloadModel.FRONT):
    """One substep under the torque tau held over dt, as ``n_inner`` steps of ``integrator``:
    (y_next, (qdd, tau_L, tip) at the substep's start)."""
    def deriv(yy, with_soil_force=True):
        d, qdd, tl, tip = plant_derivative(arm, soil, knots_x, kc_k, rho_k, yy, tau, payload_model, with_soil_force)
        return d, (qdd, tl, tip)

    if integrator is Integrator.ROS2:
        stiff = lambda yy: soil_rate_jacobian(arm, soil, knots_x, kc_k, yy)  # noqa: E731
        one = lambda f, yy, h: ros2_step(f, yy, h, stiff)  # noqa: E731
        y1, aux = one(deriv, y, dt / n_inner)
        if n_inner > 1:
            y1 = jax.lax.fori_loop(1, n_inner, lambda _, yy: one(deriv, yy, dt / n_inner)[0], y1)
        return y1, aux
    if integrator is Integrator.RK4_SPLIT:
        # the monitor's qdd, tau_L: the full derivative at the substep's start
        aux = deriv(y)[1]
        h = dt / n_inner
        half = lambda yy: soil_impulse_implicit(arm, soil, knots_x, kc_k, yy, h / 2)  # noqa: E731
        rest = lambda yy: deriv(yy, False)  # noqa: E731
        y1 = jax.lax.fori_loop(0, n_inner, lambda _, yy: rk4_split_step(rest, yy, h, half), y)
        return y1, aux
    one = INTEGRATORS[integrator]
    y1, aux = one(deriv, y, dt / n_inner)
    if n_inner > 1:  # the finer steps of a reference run; their aux is not needed
        y1 = jax.lax.fori_loop(1, n_inner, lambda _, yy: one(deriv, yy, dt / n_inner)[0], y1)
    return y1, aux


def initial_state(arm: Arm, q, qd) -> PlantState:
    """The state at t = 0: an empty bucket, the cut front at the teeth."""
    return PlantState(q, qd, jnp.zeros((), q.dtype), kin.tip_position(arm, q)[0])
