"""Rigid-body dynamics of the arm, paper (1)-(2): D(q) qdd + C(q, qd) qd + G(q) + B(qd) = tau - tau_L.

D and C qd + G, which the plant and computed torque use, are closed forms in the link and
centre-of-mass vectors (``mass_matrix``; ``coriolis_gravity``, a Newton-Euler recursion); the
centre-of-mass Jacobian forms (``coriolis``, ``gravity``) and the Christoffel symbols of D
(``christoffel_matrix``) stay as references, and tests hold the closed forms against them, the
Hessian of the kinetic energy and dV/dq. The soil payload m_s is a point mass at the bucket's
centre of mass (MODEL.md "Payload").
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from exjax import kinematics as kin
from exjax.params import Arm


def _link_vectors(arm: Arm, q):
    """((3, 2) a, (3, 2) b): each link's vector from its joint to the next, l_j u(alpha_j),
    and from its joint to its centre of mass, d_j u(alpha_j + com_angle_j)."""
    u = kin.link_units(q)
    return arm.length[:, None] * u, arm.com_dist[:, None] * kin.com_units(arm, u)


def _dot2(x, y):
    return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1]


def _cross2(x, y):
    return x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]


def _masses(arm: Arm, payload):
    """(3,) the link masses with the payload [kg] added to the bucket's."""
    return arm.mass.at[2].add(payload)


def mass_matrix(arm: Arm, q, payload=0.0):
    """(3, 3) inertia matrix D(q) [kg m^2] with an optional payload [kg] at the bucket COM.

    D_kl = sum_{i >= max(k, l)} m_i r_ik . r_il + I_i, r_ik = c_i - p_k the lever from joint
    k to centre of mass i (the centre-of-mass Jacobians' columns turned by 90 degrees; rotation
    keeps the dot products), in closed form from the link vectors: ten 2-vector dot products
    instead of building the (3, 2, 3) Jacobians and contracting them (the two-rate loop ran
    1.24x faster, session 25). Tests hold it against the Hessian of the kinetic energy in qd
    (the centres' velocities by differentiating ``com_positions``) and the one-link pendulum."""
    a, b = _link_vectors(arm, q)
    m = _masses(arm, payload)
    inertia = arm.inertia
    r21, r32 = a[0] + b[1], a[1] + b[2]
    r31 = a[0] + r32
    left = jnp.stack([b[0], r21, r31, r21, r31, r31, b[1], r32, r32, b[2]])
    right = jnp.stack([b[0], r21, r31, b[1], r32, b[2], b[1], r32, b[2], b[2]])
    dots = _dot2(left, right)
    i23, i3 = inertia[1] + inertia[2], inertia[2]
    d11 = m[0] * dots[0] + m[1] * dots[1] + m[2] * dots[2] + inertia[0] + i23
    d12 = m[1] * dots[3] + m[2] * dots[4] + i23
    d13 = m[2] * dots[5] + i3
    d22 = m[1] * dots[6] + m[2] * dots[7] + i23
    d23 = m[2] * dots[8] + i3
    d33 = m[2] * dots[9] + i3
    return jnp.stack([jnp.stack([d11, d12, d13]), jnp.stack([d12, d22, d23]), jnp.stack([d13, d23, d33])])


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
    m = _masses(arm, payload)
    return jnp.einsum("i,iak,ia->k", m, kin.com_jacobians(arm, q), _centripetal(arm, q, qd))


def potential_energy(arm: Arm, q, payload=0.0):
    """() gravitational potential energy [J], zero at z = 0 of the boom-foot frame."""
    z = kin.com_positions(arm, q)[:, 1]
    m = _masses(arm, payload)
    return arm.gravity * jnp.sum(m * z)


def kinetic_energy(arm: Arm, q, qd, payload=0.0):
    """() kinetic energy qd^T D qd / 2 [J]."""
    return 0.5 * qd @ mass_matrix(arm, q, payload) @ qd


def gravity(arm: Arm, q, payload=0.0):
    """(3,) gravity torques G(q) [N m]: sum_i m_i g (dz_i/dq)."""
    jz = kin.com_jacobians(arm, q)[:, 1, :]  # (3 links, 3 joints)
    m = _masses(arm, payload)
    return arm.gravity * (m @ jz)


def friction(arm: Arm, qd):
    """(3,) friction B(qd) [N m]: viscous plus smooth Coulomb, b_v qd + b_c tanh(qd / s)."""
    return arm.viscous * qd + arm.coulomb * jnp.tanh(qd / arm.coulomb_speed)


def coriolis_gravity(arm: Arm, q, qd, payload=0.0):
    """(3,) C(q, qd) qd + G(q) [N m] by the Newton-Euler backward recursion: with f_i = m_i
    (a_i + g e_z) (a_i the centre's acceleration at qdd = 0, as in ``coriolis``) and F_k the sum
    of f_i beyond link k, tau_k = b_k x f_k + a_k x F_{k+1} + tau_{k+1} (a_k, b_k of
    ``_link_vectors``). The same sum as ``coriolis`` + ``gravity`` (tests hold it against the
    Christoffel matrix and the gradient of the potential), in about thirty operations."""
    a, b = _link_vectors(arm, q)
    m = _masses(arm, payload)
    w2 = kin.cumsum3(qd) ** 2
    g = jnp.stack([jnp.zeros_like(arm.gravity), arm.gravity])
    base2 = -w2[0] * a[0]
    f1 = m[0] * (g - w2[0] * b[0])
    f2 = m[1] * (g + base2 - w2[1] * b[1])
    f3 = m[2] * (g + base2 - w2[1] * a[1] - w2[2] * b[2])
    t3 = _cross2(b[2], f3)
    t2 = _cross2(b[1], f2) + _cross2(a[1], f3) + t3
    t1 = _cross2(b[0], f1) + _cross2(a[0], f2 + f3) + t2
    return jnp.stack([t1, t2, t3])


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
