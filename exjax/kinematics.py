"""Planar forward kinematics and Jacobians of the 3-link arm (MODEL.md conventions).

Angles q = (theta2, theta3, theta4) are relative, counter-clockwise positive; the
absolute link angles are alpha_j = theta2 + ... + theta_j; the tip (bucket teeth) is at
x = sum_j l_j cos alpha_j, z = sum_j l_j sin alpha_j, the sign convention of the
paper's H matrix in (10).
"""
from __future__ import annotations

import jax.numpy as jnp

from exjax.fastmath import sincos
from exjax.params import Arm


def _perp(v):
    """Rotate planar vectors (..., 2) by +90 degrees: d/dq of a point about z."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def cumsum3(x):
    """Cumulative sum along the first axis of a length-3 array, as two additions.

    ``jnp.cumsum`` lowers to a reduce-window, a kernel of its own on XLA's CPU runtime
    (four per plant derivative); the additions fuse with their neighbours. Measured
    alone, the gain was within this machine's noise; kept because the published
    figures of the chaotic literal run were measured with it (it rounds differently).
    """
    s1 = x[0] + x[1]
    return jnp.stack([x[0], s1, s1 + x[2]])


def link_angles(q):
    """(3,) absolute link angles alpha [rad] from relative joint angles q [rad]."""
    return cumsum3(q)


def link_units(q):
    """(3, 2) unit vectors (cos alpha_j, sin alpha_j) along the links (``fastmath.sincos``)."""
    s, c = sincos(link_angles(q))
    return jnp.stack([c, s], axis=-1)


def com_units(arm: Arm, u):
    """(3, 2) unit vectors toward the centres of mass, at alpha_j + com_angle_j: the link units
    u (``link_units``) turned by com_angle (the angle sum by rotation, no further sin or cos)."""
    s, c = sincos(arm.com_angle)
    return jnp.stack([u[:, 0] * c - u[:, 1] * s, u[:, 1] * c + u[:, 0] * s], axis=-1)


def joint_positions(arm: Arm, q, u=None):
    """(4, 2) positions [m] of boom foot, stick joint, bucket joint and teeth (u: the link
    units, when the caller has them)."""
    seg = arm.length[:, None] * (link_units(q) if u is None else u)
    return jnp.concatenate([jnp.zeros((1, 2), seg.dtype), cumsum3(seg)])


def tip_position(arm: Arm, q):
    """(2,) bucket-teeth position [x, z] [m]."""
    return joint_positions(arm, q)[-1]


def tip_jacobian(arm: Arm, q):
    """(2, 3) d(tip)/dq [m/rad]: column k is ez x (tip - joint_k)."""
    p = joint_positions(arm, q)
    return _perp(p[-1] - p[:3]).T


def com_positions(arm: Arm, q):
    """(3, 2) centre-of-mass positions [m] of boom, stick, bucket."""
    u = link_units(q)
    return joint_positions(arm, q, u)[:3] + arm.com_dist[:, None] * com_units(arm, u)


def com_jacobians(arm: Arm, q):
    """(3, 2, 3) linear Jacobians of the centres of mass: [link, xz, joint]."""
    c = com_positions(arm, q)
    p = joint_positions(arm, q)
    # d c_i / d q_k = ez x (c_i - p_k) for joints k <= i, zero beyond.
    cols = _perp(c[:, None, :] - p[None, :3, :])  # (link i, joint k, 2)
    lower = jnp.tril(jnp.ones((3, 3)))[:, :, None]
    return jnp.swapaxes(cols * lower, 1, 2)


def angular_jacobians():
    """(3, 3) rows: d(alpha_i)/dq, the planar angular-velocity Jacobian of each link."""
    return jnp.tril(jnp.ones((3, 3)))


def contour_error(d_tip, normal):
    """() the tip error d_tip's component along the planned path's unit normal (how far the
    teeth leave the planned profile); its full length where the normal is 0 (a still plan)."""
    return jnp.where(jnp.any(normal != 0), jnp.abs(normal @ d_tip), jnp.linalg.norm(d_tip))
