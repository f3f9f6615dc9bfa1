"""Rigid-body dynamics of the arm, paper (1)-(2): D(q) qdd + C(q, qd) qd + G(q) + B(qd) = tau - tau_L.

D comes from the centre-of-mass Jacobians, C from the Christoffel symbols of D, G
from the Jacobians transposed onto gravity (tests check it against dV/dq). The soil
payload m_s is a point mass at the bucket's centre of mass (MODEL.md "Payload").
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from exjax import kinematics as kin
from exjax.params import Arm


def mass_matrix(arm: Arm, q, payload=0.0):
    """(3, 3) inertia matrix D(q) [kg m^2] with an optional payload [kg] at the bucket COM."""
    jv = kin.com_jacobians(arm, q)  # (3, 2, 3)
    jw = kin.angular_jacobians()  # (3, 3)
    m = arm.mass.at[2].add(payload)
    lin = jnp.einsum("i,iak,ial->kl", m, jv, jv)
    rot = jnp.einsum("i,ik,il->kl", arm.inertia, jw, jw)
    return lin + rot


def christoffel_matrix(arm: Arm, q, qd, payload=0.0):
    """(3, 3) Coriolis/centripetal matrix C(q, qd) from the Christoffel symbols of D.

    C[k, j] = sum_i c_ijk qd_i with c_ijk = (dD_kj/dq_i + dD_ki/dq_j - dD_ij/dq_k) / 2
    (Spong et al. 2006), so that D_dot - 2C is skew-symmetric.
    """
    t = jax.jacfwd(mass_matrix, argnums=1)(arm, q, payload)  # t[a, b, c] = dD_ab/dq_c
    c = 0.5 * (jnp.einsum("kji->ijk", t) + jnp.einsum("kij->ijk", t) - t)
    return jnp.einsum("ijk,i->kj", c, qd)


def _centripetal(arm: Arm, q, qd):
    """(3, 2) acceleration of each centre of mass at qdd = 0 [m/s^2] (see ``coriolis``)."""
    w2 = kin.cumsum3(qd) ** 2
    u = kin.link_units(q)
    seg = -(arm.length * w2)[:, None] * u
    base = kin.cumsum3(seg) - seg  # acceleration of each link's proximal joint
    return base - (arm.com_dist * w2)[:, None] * kin.com_units(arm, u)


def coriolis(arm: Arm, q, qd, payload=0.0):
    """(3,) the vector C(q, qd) qd [N m], in Newton-Euler form.

    With qdd = 0 each centre of mass has the centripetal acceleration
    a_i = -sum_{j<i} l_j w_j^2 u(alpha_j) - d_i w_i^2 u(alpha_i + offset_i), w = cumsum(qd),
    and planar links have no gyroscopic torque, so C qd = sum_i m_i Jv_i^T a_i. This
    closed form is several times cheaper than differentiating D; tests check it
    against the Christoffel matrix (``christoffel_matrix(...) @ qd``).
    """
    m = arm.mass.at[2].add(payload)
    return jnp.einsum("i,iak,ia->k", m, kin.com_jacobians(arm, q), _centripetal(arm, q, qd))


def potential_energy(arm: Arm, q, payload=0.0):
    """() gravitational potential energy [J], zero at z = 0 of the boom-foot frame."""
    z = kin.com_positions(arm, q)[:, 1]
    m = arm.mass.at[2].add(payload)
    return arm.gravity * jnp.sum(m * z)


def kinetic_energy(arm: Arm, q, qd, payload=0.0):
    """() kinetic energy qd^T D qd / 2 [J]."""
    return 0.5 * qd @ mass_matrix(arm, q, payload) @ qd


def gravity(arm: Arm, q, payload=0.0):
    """(3,) gravity torques G(q) [N m]: sum_i m_i g (dz_i/dq)."""
    jz = kin.com_jacobians(arm, q)[:, 1, :]  # (3 links, 3 joints)
    m = arm.mass.at[2].add(payload)
    return arm.gravity * (m @ jz)


def friction(arm: Arm, qd):
    """(3,) friction B(qd) [N m]: viscous plus smooth Coulomb, b_v qd + b_c tanh(qd / s)."""
    return arm.viscous * qd + arm.coulomb * jnp.tanh(qd / arm.coulomb_speed)


def coriolis_gravity(arm: Arm, q, qd, payload=0.0):
    """(3,) C(q, qd) qd + G(q) [N m] in one contraction: sum_i m_i Jv_i^T (a_i + g e_z),
    a_i of ``coriolis``. The same sum as the two apart (tests check it), with one
    batched dot instead of two in the plant's inner loop."""
    acc = _centripetal(arm, q, qd) + jnp.stack([jnp.zeros_like(arm.gravity), arm.gravity])
    m = arm.mass.at[2].add(payload)
    return jnp.einsum("i,iak,ia->k", m, kin.com_jacobians(arm, q), acc)


def bias_forces(arm: Arm, q, qd, payload=0.0):
    """(3,) N(q, qd) = C(q, qd) qd + G(q) + B(qd), paper (2)."""
    return coriolis_gravity(arm, q, qd, payload) + friction(arm, qd)


def forward_dynamics(arm: Arm, q, qd, tau, tau_load, payload=0.0):
    """(3,) joint accelerations [rad/s^2] solving paper (1) for qdd.

    Args:
        q, qd: (3,) joint angles [rad] and rates [rad/s].
        tau: (3,) actuator torques [N m].
        tau_load: (3,) soil load torques tau_L [N m] (they oppose tau, as in (1)).
        payload: () soil mass in the bucket [kg]; 0 gives the bare arm.
    """
    d = mass_matrix(arm, q, payload)
    return solve3(d, tau - tau_load - bias_forces(arm, q, qd, payload))


def solve3(a, b):
    """Solve the 3x3 system a x = b by the adjugate (Cramer's rule).

    Batched LAPACK calls for tiny matrices dominate a vmapped rollout on CPU; the
    closed form vectorises. D is symmetric positive definite with a condition number
    of about 1e3 here, well inside float64 (and float32) precision.
    """
    c0 = jnp.cross(a[1], a[2])
    c1 = jnp.cross(a[2], a[0])
    c2 = jnp.cross(a[0], a[1])
    det = a[0] @ c0
    return (c0 * b[0] + c1 * b[1] + c2 * b[2]) / det
