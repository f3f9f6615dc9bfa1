"""R-functions, template-polygon sets and the min-max correction, against exact references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exjax import control as ctl
from exjax import rfunctions as rf
from exjax import sets


def grid(n=41, r=2.0):
    g = np.linspace(-r, r, n)
    return jnp.asarray(np.stack(np.meshgrid(g, g), -1).reshape(-1, 2))


@pytest.mark.parametrize("shape", ["box", "ellipse", "polygon", "strip", "half_plane"])
def test_rfunction_signs_match_exact_membership(shape):
    x = grid()
    xn = np.asarray(x)
    if shape == "box":
        phi = rf.box(x, jnp.array([-1.0, -0.5]), jnp.array([1.0, 0.5]))
        inside = (np.abs(xn[:, 0]) < 1) & (np.abs(xn[:, 1]) < 0.5)
        on = ((np.abs(np.abs(xn[:, 0]) - 1) < 1e-12) & (np.abs(xn[:, 1]) <= 0.5)) | (
            (np.abs(np.abs(xn[:, 1]) - 0.5) < 1e-12) & (np.abs(xn[:, 0]) <= 1))
    elif shape == "ellipse":
        phi = rf.ellipse(x, jnp.zeros(2), jnp.diag(jnp.array([1.0, 0.25])))
        val = xn[:, 0] ** 2 + xn[:, 1] ** 2 / 0.25
        inside, on = val < 1 - 1e-12, np.abs(val - 1) < 1e-12
    elif shape == "polygon":  # triangle x >= -1, y >= -1, x + y <= 0
        normals = jnp.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]])
        phi = rf.convex_polygon(x, normals, jnp.array([1.0, 1.0, 0.0]))
        s = xn[:, 0] + xn[:, 1]
        inside = (xn[:, 0] > -1) & (xn[:, 1] > -1) & (s < 0)
        on = (~inside) & (xn[:, 0] >= -1) & (xn[:, 1] >= -1) & (s <= 1e-12)
    elif shape == "strip":
        phi = rf.strip(x, jnp.array([1.0, 0.0]), 0.5, 0.5)
        inside = (xn[:, 0] > 0) & (xn[:, 0] < 1)
        on = (np.abs(xn[:, 0]) < 1e-12) | (np.abs(xn[:, 0] - 1) < 1e-12)
    else:
        phi = rf.half_plane(x, jnp.array([0.0, 2.0]), 1.0)
        inside, on = xn[:, 1] < 0.5, np.abs(xn[:, 1] - 0.5) < 1e-12
    phi = np.asarray(phi)
    assert on.any() and inside.any() and (~inside & ~on).any()
    assert np.all(phi[inside] > 0)
    assert np.all(np.abs(phi[on]) < 1e-9)
    assert np.all(phi[~inside & ~on] < 0)


def test_r_operations_sign_logic():
    a = jnp.array([1.0, 1.0, -1.0, -1.0, 0.0, 2.0])
    b = jnp.array([2.0, -1.0, 1.0, -3.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(rf.r_and(a, b)) > 0, [True, False, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(rf.r_or(a, b)) > 0, [True, True, True, False, True, True])
    np.testing.assert_allclose(rf.r_and(a, b)[4:], 0.0, atol=1e-15)
    np.testing.assert_array_equal(rf.r_not(a), -a)
    g = jax.grad(lambda u: rf.r_and(u, 0.3))(0.7)
    assert np.isfinite(g)


def random_polygon_points(rng, n=12, scale=(0.02, 0.2)):
    return rng.normal(size=(n, 2)) * np.asarray(scale)


def inside_hull(points, hull_pts):
    """Exact membership in a convex hull via the half-planes of scipy's ConvexHull."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(hull_pts).equations  # a.x + b <= 0 inside
    return np.all(points @ eq[:, :2].T + eq[:, 2] <= 1e-12, axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_template_operations_are_sound(seed):
    rng = np.random.default_rng(seed)
    tmpl = sets.make_template(32, 0.1)
    pts = random_polygon_points(rng)
    h = sets.support_of_points(tmpl, jnp.asarray(pts))
    # outer: every point of the exact hull satisfies the template's half-planes
    w = rng.dirichlet(np.ones(len(pts)), size=2000)
    inner = w @ pts
    assert np.all(np.asarray(sets.rfunction(tmpl, h, jnp.asarray(inner))) >= -1e-12)
    # linear map + shift
    a = np.array([[1.0, 0.1], [0.0, 1.0]])
    c = np.array([0.003, -0.01])
    h2 = sets.linear_map(tmpl, h, jnp.asarray(a), jnp.asarray(c))
    assert np.all(np.asarray(sets.rfunction(tmpl, h2, jnp.asarray(inner @ a.T + c))) >= -1e-12)
    # strip intersection: sound and exact in e
    lo, hi = np.quantile(pts[:, 0], [0.3, 0.7])
    h3, empty = sets.intersect_strip(tmpl, h, lo, hi)
    assert not bool(empty)
    keep = inner[(inner[:, 0] >= lo) & (inner[:, 0] <= hi)]
    assert np.all(np.asarray(sets.rfunction(tmpl, h3, jnp.asarray(keep))) >= -1e-12)
    e_min, e_max, _, _ = sets.extent(tmpl, h3)
    np.testing.assert_allclose([e_min, e_max], [lo, hi], rtol=1e-9)


def test_strip_outside_is_empty():
    tmpl = sets.make_template(16, 0.1)
    h = sets.box_supports(tmpl, jnp.array([-1.0, -1.0]), jnp.array([1.0, 1.0]))
    _, empty = sets.intersect_strip(tmpl, h, 1.5, 2.0)
    assert bool(empty)


def test_box_supports_equal_the_best_corner_exactly():
    tmpl = sets.make_template(32, 0.1)
    rng = np.random.default_rng(2)
    for _ in range(200):
        lo = rng.normal(size=2)
        hi = lo + np.abs(rng.normal(size=2))
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        n = np.asarray(tmpl.normals)
        ref = np.max(corners[:, :1] * n[:, 0] + corners[:, 1:] * n[:, 1], axis=0)
        np.testing.assert_array_equal(np.asarray(sets.box_supports(tmpl, jnp.asarray(lo), jnp.asarray(hi))), ref)


def test_strip_cut_matches_sutherland_hodgman():
    """The O(M) strip cut against an independent clip of the polygon (NumPy baseline's)."""
    from benchmarks.numpy_baseline import clip_strip

    tmpl = sets.make_template(32, 0.1)
    rng = np.random.default_rng(4)
    normals = np.asarray(tmpl.normals)
    n_empty = 0
    for _ in range(300):
        pts = rng.normal(size=(int(rng.integers(1, 9)), 2)) * [0.01, 0.2]
        h = sets.support_of_points(tmpl, jnp.asarray(pts))
        lo = float(rng.normal() * 0.01)
        hi = lo + float(abs(rng.normal()) * 0.01)
        got, empty = sets.intersect_strip(tmpl, h, lo, hi)
        ref = clip_strip(normals, np.asarray(h), lo, hi)
        assert bool(empty) == (ref is None)
        if ref is None:
            n_empty += 1
            continue
        np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    assert 0 < n_empty < 300  # both kinds of case were exercised


def _e_dot_slab(rng, pts):
    lo = float(rng.normal() * 0.2)
    return np.array([0.0, 1.0]), lo, lo + float(abs(rng.normal()) * 0.2)


def _any_slab(rng, pts):
    c = np.array([1.0, -rng.uniform(0, 0.1)]) if rng.random() < 0.7 else rng.normal(size=2)
    proj = pts @ c
    lo = float(rng.uniform(proj.min(), proj.max()) + rng.normal() * 0.3 * np.ptp(proj) - 0.01 * abs(c[0]))
    return c, lo, lo + float(abs(rng.normal()) * (np.ptp(proj) + 0.01))


@pytest.mark.parametrize("seed, draw, cut, tol", [
    (5, _e_dot_slab, lambda t, h, c, lo, hi: sets.intersect_slab(t, h, (0.0, 1.0), lo, hi), 1e-12),  # A61's e_dot cut
    (6, _any_slab, lambda t, h, c, lo, hi: sets.intersect_slab(t, h, jnp.asarray(c), lo, hi), 1e-11)])
def test_slab_cut_matches_a_clip(seed, draw, cut, tol):
    """The cut by lo <= c . x <= hi (the e_dot strip; any direction) against the
    Sutherland-Hodgman clip in coordinates whose first axis is c (an independent route)."""
    from benchmarks.numpy_baseline import clip_polygon, template_vertices

    tmpl = sets.make_template(32, 0.1)
    rng = np.random.default_rng(seed)
    normals = np.asarray(tmpl.normals)
    n_empty = 0
    for _ in range(300):
        pts = rng.normal(size=(int(rng.integers(1, 9)), 2)) * [0.01, 0.2]
        h = sets.support_of_points(tmpl, jnp.asarray(pts))
        c, lo, hi = draw(rng, pts)
        rot = np.array([[c[0], c[1]], [-c[1], c[0]]])  # first row c: the clip's e is c . x
        got, empty = cut(tmpl, h, c, lo, hi)
        poly = clip_polygon(template_vertices(normals, np.asarray(h)) @ rot.T, lo, hi)
        assert bool(empty) == (len(poly) == 0)
        if len(poly) == 0:
            n_empty += 1
            continue
        ref = (np.linalg.solve(rot, poly.T).T @ normals.T).max(axis=0)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=tol * np.abs(ref).max())
    assert 0 < n_empty < 300


def test_template_tightness_on_a_box():
    tmpl = sets.make_template(32, 0.1)
    h = sets.box_supports(tmpl, jnp.array([-0.01, -0.1]), jnp.array([0.02, 0.3]))
    np.testing.assert_allclose(sets.extent(tmpl, h), [-0.01, 0.02, -0.1, 0.3], rtol=1e-9)


def test_min_max_against_brute_force():
    rng = np.random.default_rng(3)
    p = np.array([[3.2, 1.12], [1.12, 1.86]])
    g = np.array([0.005, 0.1])
    for _ in range(5):
        verts = rng.normal(size=(9, 2)) * [0.05, 0.5]
        r = rng.uniform(0.001, 0.7)
        da, bound = ctl.min_max_correction(jnp.asarray(verts), jnp.asarray(g), jnp.asarray(p), r)
        grid_da = np.linspace(-20, 20, 400001)
        z = verts[None] - grid_da[:, None, None] * g
        obj = np.max(np.einsum("nki,ij,nkj->nk", z, p, z), axis=1) + r * grid_da**2
        assert float(bound) <= obj.min() + 1e-12
        np.testing.assert_allclose(float(bound), obj.min(), rtol=1e-6)
        # the reported bound is the exact max over the vertices at the chosen da
        zc = verts - float(da) * g
        np.testing.assert_allclose(float(bound), np.max(np.einsum("ki,ij,kj->k", zc, p, zc)) + r * float(da) ** 2)


def test_min_max_bisection_attains_the_dual_optimum():
    """On polygons shaped as the rollout's (template sets of random point clouds), the
    bisection's bound equals the exact optimum of the dual, and the dual's own value is
    attained by the primal at its minimiser (no duality gap)."""
    rng = np.random.default_rng(5)
    tmpl = sets.make_template(32, 0.1)
    p = jnp.array([[3.2, 1.12], [1.12, 1.86]])
    g = jnp.array([0.005, 0.1])
    n = 2000
    pts = rng.normal(size=(n, 6, 2)) * [0.01, 0.2] + rng.normal(size=(n, 1, 2)) * [0.01, 0.1]
    verts = jax.vmap(lambda q: sets.vertices(tmpl, sets.support_of_points(tmpl, q)))(jnp.asarray(pts))
    r = jnp.asarray(rng.uniform(0.001, 1.0, n))
    _, bound = jax.vmap(ctl.min_max_correction, (0, None, None, 0))(verts, g, p, r)
    da_d, best = jax.vmap(ctl.min_max_dual, (0, None, None, 0))(verts, g, p, r)
    rel = np.asarray((bound - best) / best)
    assert rel.min() > -1e-12  # the bisection's bound is a primal value: never below the optimum
    assert rel.max() < 1e-12
    z = np.asarray(verts) - np.asarray(da_d)[:, None, None] * np.asarray(g)
    primal = np.max(np.einsum("nki,ij,nkj->nk", z, np.asarray(p), z), axis=1) + np.asarray(r) * np.asarray(da_d) ** 2
    np.testing.assert_allclose(primal, np.asarray(best), rtol=1e-12)


def test_min_max_gradient_with_repeated_vertices():
    """A polygon cut by a strip repeats vertices to round-off (every face the strip crosses
    passes through the crossing point). Where one vertex's line is active at the optimum,
    da = s / a; until session 19 two copies of that vertex, told apart by a slope difference
    of round-off, gave a kink of 0 / 0, the guard returned the bracket's midpoint, and da's
    gradient was 0 (found as the literal loop's tuning gradient off by 20 %). The reference is
    exact: scaling Z by lambda scales the minimiser by lambda, so d da / d lambda at 1 is da."""
    rng = np.random.default_rng(0)
    p = jnp.array([[3.2, 1.12], [1.12, 1.86]])
    g = jnp.array([0.005, 0.1])
    n = 300
    box = rng.uniform(0.5, 1.5, size=(n, 4)) * [0.0167, -0.0228, 0.108, -0.128]
    corners = np.stack([box[:, [0, 2]], box[:, [1, 2]], box[:, [1, 3]], box[:, [0, 3]]], axis=1)  # (n, 4, 2)
    # 8 copies of each corner, a few ulps apart: lines whose c may agree to the bit while
    # their slopes s do not (the rollout's case)
    ulps = rng.integers(-4, 5, size=(n, 4, 8, 2))
    verts = jnp.asarray((corners[:, :, None, :] * (1 + ulps * np.finfo(float).eps)).reshape(n, 32, 2))

    def da(v, sc):
        return ctl.min_max_correction(v * sc, g, p, 0.5)[0]

    ad = jax.jit(jax.vmap(jax.grad(da, argnums=1), (0, None)))(verts, 1.0)
    val = np.asarray(jax.jit(jax.vmap(da, (0, None)))(verts, 1.0))
    assert np.median(np.abs(val)) > 1e-2  # da moves with the scale: a zero gradient is wrong
    np.testing.assert_allclose(np.asarray(ad), val, rtol=1e-6, atol=1e-12)
def test_disturbance_set_contains_bang_bang_responses():
    """W = {int b(s) u(s) ds}: extreme (bang-bang) and random inputs land inside its supports."""
    tmpl = sets.make_template(32, 0.1)
    ts, nq = 0.1, 400
    b = np.asarray(ctl.design_model([1.0] * 3, [1.2] * 3, ts, two_rate=False, n_quad=nq)[2][0])
    lo, hi = -3.0, 5.0
    h = sets.segment_integral_supports(tmpl, b, ts, lo, hi, nq)
    rng = np.random.default_rng(0)
    ds = ts / nq
    us = [np.where(np.arange(nq) < k, hi, lo) for k in range(0, nq + 1, 20)]
    us += [np.where(np.arange(nq) < k, lo, hi) for k in range(0, nq + 1, 20)]
    us += list(rng.uniform(lo, hi, size=(50, nq)))
    w = np.stack([(u[:, None] * b).sum(0) * ds for u in us])
    assert np.all(np.asarray(sets.rfunction(tmpl, h, jnp.asarray(w))) >= -1e-15)


def test_design_model_matches_scipy():
    import scipy.linalg

    kp, kv, ts = [400.0, 25.0, 1.0], [40.0, 8.0, 1.2], 0.1
    phi, gam, b = ctl.design_model(kp, kv, ts, two_rate=True, n_quad=50)
    for j in range(3):
        a = np.array([[0.0, 1.0], [-kp[j], -kv[j]]])
        np.testing.assert_allclose(phi[j], scipy.linalg.expm(a * ts), rtol=1e-10, atol=1e-14)
        quad = sum(scipy.linalg.expm(a * s)[:, 1] for s in (np.arange(20000) + 0.5) * ts / 20000) * ts / 20000
        np.testing.assert_allclose(gam[j], quad, rtol=1e-6)
        s = (24 + 0.5) * ts / 50
        np.testing.assert_allclose(b[j, 24], scipy.linalg.expm(a * (ts - s))[:, 1], rtol=1e-10)
