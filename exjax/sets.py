"""Information sets of one joint's (e, e_dot) plane, stored as template polygons.

Storage (docs/estimator.md): a convex polygon is kept as its support values h_i in M
fixed directions n_i (sorted counter-clockwise), always *tight*: h_i is the support
of the set in n_i. The set {x : n_i . x <= h_i} is then an outer approximation whose
vertices are the intersections of neighbouring lines. Every operation computes the
exact support of its exact result in the template directions, so each stored set
contains the exact set (sound); the only loss is the polygon's wrapping in M fixed
directions. Shapes are fixed: (M,) per set, (M, 2) for vertices.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from exjax import rfunctions as rf


class Template(NamedTuple):
    """Fixed template directions and the inverses that give the polygon's vertices."""

    normals: jnp.ndarray  # (M, 2)
    vertex_maps: jnp.ndarray  # (M, 2, 2): inv([n_i; n_{i+1}])


def make_template(n_dirs: int, scale: float) -> Template:
    """Directions evenly spaced in the plane (e, scale * e_dot).

    ``scale`` (a time, e.g. Ts) balances the units of e [rad] and e_dot [rad/s]; the
    directions include +-e and +-e_dot (n_dirs a multiple of 4) so that the bounding
    box, and the tracking bound, are read off exactly.
    """
    if n_dirs < 8 or n_dirs % 4:
        raise ValueError("n_dirs must be a multiple of 4, at least 8")
    phi = 2 * np.pi * np.arange(n_dirs) / n_dirs
    normals = np.stack([np.cos(phi), np.sin(phi) / scale], axis=-1)
    pairs = np.stack([normals, np.roll(normals, -1, axis=0)], axis=1)  # (M, 2, 2)
    return Template(jnp.asarray(normals), jnp.asarray(np.linalg.inv(pairs)))


def axis_index(template: Template):
    """Indices of the +e, +e_dot, -e, -e_dot directions."""
    m = template.normals.shape[0]
    return 0, m // 4, m // 2, 3 * m // 4


def _dot2(points, normals):
    """(..., K, M) = points (..., K, 2) . normals (M, 2) with the 2-term sum written out.

    Contractions of length 2 as multiply-adds fuse into one loop on CPU; as batched
    dot products (what vmap makes of a matmul) they cost several times more.
    """
    return points[..., :, 0:1] * normals[:, 0] + points[..., :, 1:2] * normals[:, 1]


def vertices(template: Template, h):
    """(M, 2) polygon vertices of tight supports h (M,)."""
    hn = jnp.roll(h, -1)
    vm = template.vertex_maps
    return jnp.stack([vm[:, 0, 0] * h + vm[:, 0, 1] * hn, vm[:, 1, 0] * h + vm[:, 1, 1] * hn], axis=-1)


def support_of_points(template: Template, points):
    """(M,) supports of the convex hull of points (K, 2)."""
    return jnp.max(_dot2(points, template.normals), axis=0)  # (K, M) -> (M,)


def box_supports(template: Template, lo, hi):
    """(M,) supports of the box lo <= x <= hi (lo, hi: (2,)).

    The support of a box splits by coordinate, max(n_x lo_x, n_x hi_x) +
    max(n_y lo_y, n_y hi_y): the same number as the best of the four corners (the
    rounded sum of the two maxima is one of the four rounded corner sums, and rounding
    is monotone), elementwise instead of a reduction.
    """
    n = template.normals
    return (jnp.maximum(n[:, 0] * lo[0], n[:, 0] * hi[0]) + jnp.maximum(n[:, 1] * lo[1], n[:, 1] * hi[1]))


def linear_map(template: Template, h, a, shift):
    """(M,) supports of A X + shift for a tight set X; A: (2, 2), shift: (2,)."""
    v = vertices(template, h)
    mapped = jnp.stack([a[0, 0] * v[:, 0] + a[0, 1] * v[:, 1], a[1, 0] * v[:, 0] + a[1, 1] * v[:, 1]], -1)
    return support_of_points(template, mapped + shift)


def intersect_slab(template: Template, h, c, lo, hi):
    """Exact X AND {lo <= c . x <= hi} for a direction c (2,): supports (M,) and an
    emptiness flag (paper (20) for c = (1, 0): ``intersect_strip``).

    The largest n_i . x over the cut polygon is h_i if face i (the edge between
    vertices i-1 and i, where n_i . x = h_i) meets the slab; otherwise the maximiser
    over X lies beyond one of the slab's lines, and by convexity the maximiser over the
    cut lies on that line, at one of the two points where X's boundary crosses it (a
    line crosses a convex polygon's boundary at most twice, once going up in c . x, once
    going down). So each support is h_i or the better of two crossing points: O(M),
    where the hull of all candidate points costs O(M^2). ``tests/test_sets.py`` holds
    it against a Sutherland-Hodgman clip.
    """
    hn = jnp.roll(h, -1)
    vm = template.vertex_maps  # vertex i (on lines i and i+1), its coordinates apart:
    vx = vm[:, 0, 0] * h + vm[:, 0, 1] * hn  # reductions then run along the last axis
    vy = vm[:, 1, 0] * h + vm[:, 1, 1] * hn
    p = c[0] * vx + c[1] * vy  # vertex i's coordinate along c
    pw, wx, wy = jnp.roll(p, -1), jnp.roll(vx, -1), jnp.roll(vy, -1)
    n = template.normals
    line_h, found = [], [jnp.any((p >= lo) & (p <= hi))]
    for line in (lo, hi):
        t = (line - p) / jnp.where(pw != p, pw - p, 1.0)
        cx, cy = vx + t * (wx - vx), vy + t * (wy - vy)  # the crossing on edge i
        best = None
        for cross in ((p < line) & (pw >= line), (p > line) & (pw <= line)):
            # at most one edge is selected: masked sums instead of a (slow) gather
            x, y, hit = jnp.sum(jnp.where(cross, cx, 0.0)), jnp.sum(jnp.where(cross, cy, 0.0)), jnp.any(cross)
            val = jnp.where(hit, n[:, 0] * x + n[:, 1] * y, -jnp.inf)
            best = val if best is None else jnp.maximum(best, val)
            found.append(hit)
        line_h.append(best)
    p_prev = jnp.roll(p, 1)  # face i runs from vertex i-1 to vertex i
    f_lo, f_hi = jnp.minimum(p_prev, p), jnp.maximum(p_prev, p)
    meets = (f_hi >= lo) & (f_lo <= hi)
    empty = ~(found[0] | found[1] | found[2] | found[3] | found[4])
    return jnp.where(meets, h, jnp.where(f_lo > hi, line_h[1], line_h[0])), empty


def intersect_strip(template: Template, h, lo, hi):
    """X AND {lo <= e <= hi}, the measurement strip of paper (20) (``intersect_slab``, c = (1, 0))."""
    return intersect_slab(template, h, (1.0, 0.0), lo, hi)


def rfunction(template: Template, h, x):
    """R-function of the template polygon at points x (..., 2): >0 inside, <0 outside."""
    return rf.convex_polygon(x, template.normals, h)


def strip_rfunction(x, lo, hi):
    """R-function of the measurement strip lo <= e <= hi in the (e, e_dot) plane."""
    return rf.strip(x, jnp.array([1.0, 0.0]), 0.5 * (lo + hi), 0.5 * (hi - lo))


def extent(template: Template, h):
    """Bounding box of the set: (e_min, e_max, edot_min, edot_max)."""
    ie, iv, ime, imv = axis_index(template)
    n = template.normals
    return h[ime] / n[ime, 0], h[ie] / n[ie, 0], h[imv] / n[imv, 1], h[iv] / n[iv, 1]


def segment_integral_supports(template: Template, b_of_s, ts: float, lo, hi, n_quad: int = 400):
    """(..., M) supports of W = {int_0^Ts b(s) u(s) ds : lo <= u(s) <= hi}, an upper bound.

    The reachable set of a bounded scalar input through b(s) (2,). Its support in
    direction n is int max(lo n.b, hi n.b) ds; composite midpoint quadrature, then an
    inflation of 1e-3 relative (the integrand is smooth but for its kink) plus a floor,
    so the value returned is never below the true support.

    Args:
        b_of_s: (Q, 2) b evaluated at the Q = n_quad midpoints, as a NumPy array.
        lo, hi: (...,) input bounds (broadcast).
    """
    ds = ts / n_quad
    proj = jnp.asarray(b_of_s) @ template.normals.T  # (Q, M)
    lo = jnp.asarray(lo)[..., None, None]
    hi = jnp.asarray(hi)[..., None, None]
    val = jnp.sum(jnp.maximum(lo * proj, hi * proj), axis=-2) * ds
    scale = jnp.sum(jnp.abs(proj), axis=0) * ds * jnp.maximum(jnp.abs(lo[..., 0, :]), jnp.abs(hi[..., 0, :]))
    return val + 1e-3 * scale + 1e-15
