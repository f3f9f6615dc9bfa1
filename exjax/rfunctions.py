"""R-functions (Rvachev), paper (21)-(22): real functions whose sign describes a set.

phi > 0 inside, phi = 0 on the boundary, phi < 0 outside. The R-operations keep that
sign logic exactly: (a AND_R b) >= 0 iff a >= 0 and b >= 0, and likewise for OR.
All functions broadcast over leading point dimensions (points are (..., 2)).
"""
from __future__ import annotations

import jax.numpy as jnp


def r_and(a, b):
    """R-conjunction, paper (22): a + b - sqrt(a^2 + b^2).

    The square root is taken plainly rather than by ``jnp.hypot``, whose rescaling
    against overflow cost 10 % of a Monte-Carlo run: the arguments here are distances
    in the (e, e_dot) plane, far from float overflow, and a square that underflows
    only moves values below the containment tolerance.
    """
    return a + b - jnp.sqrt(a * a + b * b)


def r_or(a, b):
    """R-disjunction: a + b + sqrt(a^2 + b^2)."""
    return a + b + jnp.sqrt(a * a + b * b)


def r_not(a):
    """R-negation: the complement's function."""
    return -a


def r_and_all(values, axis=-1):
    """R-conjunction folded over one axis (left to right)."""
    values = jnp.moveaxis(values, axis, 0)
    out = values[0]
    for v in values[1:]:
        out = r_and(out, v)
    return out


def half_plane(x, normal, offset):
    """{x : normal . x <= offset}, as the signed distance (offset - n.x) / |n|."""
    normal = jnp.asarray(normal)
    return (offset - x @ normal) / jnp.linalg.norm(normal)


def strip(x, normal, center, half_width):
    """{x : |normal . x - center| <= half_width}: the conjunction of two half-planes."""
    n = jnp.asarray(normal)
    s = (x @ n - center) / jnp.linalg.norm(n)
    w = half_width / jnp.linalg.norm(n)
    return r_and(w - s, w + s)


def box(x, lo, hi):
    """Axis-aligned box lo <= x <= hi (lo, hi: (2,))."""
    c = 0.5 * (jnp.asarray(lo) + jnp.asarray(hi))
    w = 0.5 * (jnp.asarray(hi) - jnp.asarray(lo))
    return r_and(strip(x, jnp.array([1.0, 0.0]), c[0], w[0]), strip(x, jnp.array([0.0, 1.0]), c[1], w[1]))


def ellipse(x, center, shape):
    """{x : (x-c)^T S^-1 (x-c) <= 1}, S symmetric positive definite (2, 2).

    1 - quadratic form: positive inside, zero on the boundary (not a distance).
    """
    d = x - jnp.asarray(center)
    s_inv = jnp.linalg.inv(jnp.asarray(shape))
    return 1.0 - jnp.einsum("...i,ij,...j->...", d, s_inv, d)


def convex_polygon(x, normals, offsets):
    """{x : normals_i . x <= offsets_i for all i}: R-conjunction of the half-planes.

    Args:
        x: (..., 2) points. normals: (m, 2). offsets: (m,).
    """
    norms = jnp.linalg.norm(normals, axis=-1)
    proj = x[..., 0:1] * normals[:, 0] + x[..., 1:2] * normals[:, 1]  # length-2 dot, fused on CPU
    d = (offsets - proj) / norms  # (..., m)
    return r_and_all(d, axis=-1)
