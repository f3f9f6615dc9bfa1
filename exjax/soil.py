"""Digging resistance, paper (3)-(5): Dombrovskij's F_t = k_c b h, F_n = psi F_t, tau_L = J^T F_r.

Signs (docs/assumptions.md A6): ``soil_force`` is the force the soil exerts on the
teeth; F_t opposes the tip velocity, F_n is normal to it and points out of the soil
for a drag toward the machine. The load torque tau_L of (1) is what the actuators
must overcome, tau_L = J^T F_r with F_r = -F_soil, so it enters (1) as tau - tau_L.

The plant's force has two forms (``config.SoilContact``, A58): ``soil_force``, quasi-static,
its direction the velocity's, fading in over ``speed_eps`` (the literal reading, and the
controller's estimate); and the elastic contact, ``elastic_force`` with the state of
``shear_rate``, which builds the same force up over ``contact_length`` of travel and holds it
at rest (the two-rate family's plant).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from exjax import kinematics as kin
from exjax.config import PayloadModel
from exjax.params import Arm, Soil


def smooth_relu(x, width):
    """Softplus of width ``width``: ~max(x, 0), smooth so gradients flow through contact."""
    return width * jax.nn.softplus(x / width)


def cut_depth(soil: Soil, tip):
    """() cut thickness h [m]: depth of the teeth below the flat ground, smoothly zero above."""
    return depth_below(soil, soil.ground_z - tip[1])


def depth_below(soil: Soil, height):
    """The cut depth for ground - teeth height [m] (``cut_depth`` without the kinematics; monotone)."""
    return smooth_relu(height, soil.depth_smoothing)


def soil_profile_value(knots_x, values, x):
    """Soil property at horizontal tip position x [m], piecewise linear in (knots_x, values).

    Holding the end values outside the knots. This is how k_c and rho_s vary along the cut.
    ``values`` is (K,) or (K, n): n profiles on the same knots in one product.
    Written as a sum of hat functions (same values as ``jnp.interp``): with few knots
    this avoids the search and gather that are slow inside a vmapped plant on CPU.
    """
    x = jnp.clip(x, knots_x[0], knots_x[-1])
    left = jnp.concatenate([knots_x[:1] - 1.0, knots_x[:-1]])
    right = jnp.concatenate([knots_x[1:], knots_x[-1:] + 1.0])
    up = (x - left) / (knots_x - left)
    down = (right - x) / (right - knots_x)
    hat = jnp.clip(jnp.minimum(up, down), 0.0, 1.0)
    return hat @ values


def soil_force(soil: Soil, tip, tip_vel, kc):
    """(2,) Cartesian force of the soil on the teeth [N], paper (3)-(4).

    Args:
        tip, tip_vel: (2,) teeth position [m] and velocity [m/s].
        kc: () specific cutting force at this point of the cut [N/m^2].
    """
    # F_t direction: against the velocity, fading smoothly to zero at rest.
    return _cutting_force(soil, tip, kc, -tip_vel / jnp.sqrt(tip_vel @ tip_vel + soil.speed_eps**2))


def _cutting_force(soil: Soil, tip, kc, d):
    """(2,) k_c b h (d + psi d turned by +90 deg): F_t along d (|d| <= 1), F_n = psi |F_t| normal
    to it, up for a drag toward the machine."""
    ft = kc * soil.width * cut_depth(soil, tip)
    return ft * (d + soil.psi * jnp.stack([-d[1], d[0]]))


CONTACT_SPEED_FLOOR = 1e-4
"""[m/s] under the elastic contact's |u|: the rate is smooth at rest (finite gradients), a held
force relaxes at 1e-4 / contact_length per second (1 % per s at 1 cm), and |shear| < 1 strictly
(|shear| <= 1 holds for the exact flow without it). A load below failure makes the teeth creep
at about 1e-4 m/s x load / (k_c b h): the fade's creep with eps = 1e-4 m/s instead of 0.01."""


def shear_rate(soil: Soil, tip_vel, shear):
    """(2,) d shear / dt of the elastic (Dahl) contact, docs/assumptions.md A58.

    ``shear`` is the tangential cutting force over its failure value k_c b h, as a vector
    along the motion it resists: (u - |u| shear) / contact_length, u the teeth's velocity.
    At rest it is held (the soil's elastic reaction; it creeps only at the speed floor,
    ``CONTACT_SPEED_FLOOR``); in steady motion it turns to
    u / |u| (the quasi-static force of (3)) over contact_length of travel; |shear| <= 1 is
    invariant (on |shear| = 1 the rate points inward). The rate does not depend on the cut depth:
    in the air shear follows the motion too, so the teeth enter the soil with it developed and
    the force comes in with the depth (the build-up over contact_length acts at reversals).
    """
    speed = jnp.sqrt(tip_vel @ tip_vel + CONTACT_SPEED_FLOOR**2)
    return (tip_vel - speed * shear) / soil.contact_length


def elastic_force(soil: Soil, tip, shear, kc):
    """(2,) force of the soil on the teeth [N] of the elastic contact: F_t = -k_c b h shear,
    F_n = psi |F_t| at +90 deg from F_t (as ``soil_force`` with shear for the velocity's unit)."""
    return _cutting_force(soil, tip, kc, -shear)


def load_torque(arm: Arm, soil: Soil, q, qd, kc):
    """(3,) joint load torques tau_L = J(q)^T F_r [N m], F_r = -soil_force (paper (5))."""
    jac = kin.tip_jacobian(arm, q)
    tip = kin.tip_position(arm, q)
    return -jac.T @ soil_force(soil, tip, jac @ qd, kc)


def payload_rates(soil: Soil, tip, tip_vel, rho, front, payload, model: PayloadModel):
    """(dm_s/dt [kg/s], d front/dt [m/s]): the soil entering the bucket, and the cut front.

    FRONT (the default, docs/assumptions.md A55): the bucket takes in the soil its teeth cut
    fresh. The drag is toward the machine (-x); ``front`` is the smallest x the teeth have
    reached, and soil enters at rho b h (the cut's cross-section times the advance) only
    while the teeth advance past it, so a back-and-forth of the bucket re-cuts nothing. The
    front's step is a logistic of width ``depth_smoothing`` (gradients flow; the front trails
    the teeth by a few widths while they advance). SPEED (MODEL.md, before session 13):
    rho b h |v_tip| whatever the direction, and ``front`` does not move.
    Both stop filling as the payload reaches rho x ``bucket_volume`` (a linear fade over its
    last 5 %; inf: no capacity), rho the density at the teeth.
    """
    h = cut_depth(soil, tip)
    fill = jnp.clip((1.0 - payload / (rho * soil.bucket_volume)) / 0.05, 0.0, 1.0)
    if model is PayloadModel.SPEED:
        speed = jnp.sqrt(tip_vel @ tip_vel + soil.speed_eps**2) - soil.speed_eps
        return rho * soil.width * h * speed * fill, jnp.zeros_like(front)
    # the advance speed max(-v_x, 0); a smooth ramp would let soil enter at rest
    adv = jax.nn.relu(-tip_vel[0]) * jax.nn.sigmoid((front - tip[0]) / soil.depth_smoothing)
    return rho * soil.width * h * adv * fill, -adv


def paper_load_torque(arm: Arm, q, ft, fn, theta_b):
    """(3,) tau_L in the triangular form of paper (5), an independent reference for tests.

    Delta tau_j = l_j (F_t sin phi_j + F_n cos phi_j), phi_j the angle from link j's axis
    to the direction of F_t in F_r (phi_4 = theta_b, phi_3 = theta_4 + theta_b,
    phi_2 = theta_3 + theta_4 + theta_b), F_n of F_r at +90 deg from F_t. The printed
    paper's signs are not one consistent convention (docs/assumptions.md A6).
    """
    th2, th3, th4 = q
    phi = jnp.stack([th3 + th4 + theta_b, th4 + theta_b, theta_b])
    dtau = arm.length * (ft * jnp.sin(phi) + fn * jnp.cos(phi))
    tri = jnp.triu(jnp.ones((3, 3)))
    return tri @ dtau
