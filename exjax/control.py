"""Computed-torque control (6)-(7), its sampled-data error model (14), and the
guaranteed-cost correction delta_a, the min-max (16)-(17).

With diagonal K_p, K_v and the block-diagonal P of the paper, each joint's (e, e_dot)
is its own 2-D problem; everything below works per joint on (3, ...) arrays.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from exjax import dynamics as dyn
from exjax.config import CONTROLLERS  # noqa: F401  (the names, re-exported)
from exjax import soil as soil_mod
from exjax.params import Arm, Soil, pytree_dataclass



@pytree_dataclass
class Gains:
    """Per-joint gains and cost weights (all (3,)).

    kp, kv: outer-loop gains of a = qdd_d + Kv e_dot + Kp e [1/s^2], [1/s].
    p11, p12, p22: the 2x2 blocks of P in (16) for each joint.
    r: the diagonal of R in (16).
    """

    kp: jnp.ndarray
    kv: jnp.ndarray
    p11: jnp.ndarray
    p12: jnp.ndarray
    p22: jnp.ndarray
    r: jnp.ndarray


def paper_gains() -> Gains:
    """P and R of the paper (section 5) with K_p = I, K_v = 1.2 I (MODEL.md inference)."""
    o = jnp.ones(3)
    return Gains(kp=o, kv=1.2 * o, p11=3.2 * o, p12=1.12 * o, p22=1.86 * o, r=jnp.array([0.7, 0.5, 0.2]))


def lyapunov_p(kp: float, kv: float, q: float) -> np.ndarray:
    """Continuous Lyapunov solution of A^T P + P A = -q I for one joint's A of (8)."""
    a = np.array([[0.0, 1.0], [-kp, -kv]])
    return scipy.linalg.solve_continuous_lyapunov(a.T, -q * np.eye(2))


def p_blocks(g: Gains):
    """(3, 2, 2) per-joint P blocks."""
    return jnp.stack([jnp.stack([g.p11, g.p12], -1), jnp.stack([g.p12, g.p22], -1)], -2)


def zoh_model(ts: float):
    """Exact one-period model of the single-rate loop, per joint (docs/estimator.md).

    With the commanded acceleration held over Ts, e_{k+1} = F x_k + G (qdd_d(t_k) - a_k)
    + d_k + w_k: F = [[1, Ts], [0, 1]], G = [Ts^2/2, Ts], w_k the response to
    eta(s) = a_k - qdd(s). Returns (F (2, 2), G (2,)).
    """
    f = np.array([[1.0, ts], [0.0, 1.0]])
    g = np.array([ts**2 / 2, ts])
    return f, g


def design_model(kp, kv, ts: float, two_rate: bool, n_quad: int = 400):
    """Per-joint design model x_{k+1} = Phi x_k + ... - Gam delta_a + w_k and the input
    response b(s) that maps eta(s) into w_k. Differentiable in (kp, kv).

    Single-rate: Phi = F, Gam = G of ``zoh_model`` and b(s) = (Ts - s, 1).
    Two-rate: the paper's A_d = expm(A Ts), B_d = int_0^Ts expm(A s) B ds of (8) -> (14),
    and b(s) = expm(A (Ts - s)) B.

    Returns:
        phi (3, 2, 2), gam (3, 2), b_s (3, Q, 2) at the Q = n_quad quadrature midpoints.
    """
    s = (jnp.arange(n_quad) + 0.5) * ts / n_quad
    if not two_rate:
        f, g = zoh_model(ts)
        b = jnp.stack([ts - s, jnp.ones_like(s)], axis=-1)
        return (jnp.broadcast_to(jnp.asarray(f), (3, 2, 2)), jnp.broadcast_to(jnp.asarray(g), (3, 2)),
                jnp.broadcast_to(b, (3, n_quad, 2)))
    kp, kv = jnp.asarray(kp, float), jnp.asarray(kv, float)

    def one(p, v):
        a = jnp.array([[0.0, 1.0], [-p, -v]])
        big = jnp.zeros((3, 3)).at[:2, :2].set(a * ts).at[1, 2].set(ts)
        e = jax.scipy.linalg.expm(big)
        b = jax.vmap(lambda si: jax.scipy.linalg.expm(a * (ts - si))[:, 1])(s)
        return e[:2, :2], e[:2, 2], b

    return jax.vmap(one)(kp, kv)


def held_responses(kp, kv, ts: float, n_sub: int):
    """(3, n_sub, 2) per joint, the two-rate design model's exact response at the period's end to a
    unit input held over substep i: expm(A (Ts - (i + 1) dt)) int_0^dt expm(A u) B du, dt = Ts / n_sub
    (A71's known shift; ``design_model``'s b_s at midpoints times dt is this to O(kp dt^2))."""
    dt = ts / n_sub

    def one(p, v):
        a = jnp.array([[0.0, 1.0], [-p, -v]])
        big = jnp.zeros((3, 3)).at[:2, :2].set(a * dt).at[1, 2].set(dt)
        held = jax.scipy.linalg.expm(big)[:2, 2]
        return jax.vmap(lambda i: jax.scipy.linalg.expm(a * (ts - (i + 1) * dt)) @ held)(jnp.arange(n_sub))

    return jax.vmap(one)(jnp.asarray(kp, float), jnp.asarray(kv, float))


def _min_max_terms(verts, g_vec, p, r):
    """a, s (K,), c (K,) of f(da) = a da^2 + max_i (c_i - 2 s_i da), the objective of (17)."""
    pg = p @ g_vec
    a = g_vec @ pg + r
    x, v = verts[:, 0], verts[:, 1]
    s = x * pg[0] + v * pg[1]
    c = p[0, 0] * x * x + 2 * p[0, 1] * x * v + p[1, 1] * v * v
    return a, s, c


def min_max_correction(verts, g_vec, p, r, iters: int = 24, limit=jnp.inf):
    """Solve min_da max_{z in Z} (z - G da)^T P (z - G da) + r da^2 for one joint, (17).

    Z is a convex polygon given by its vertices (K, 2) (the max of a convex function
    over Z is at a vertex). All K quadratics share the leading coefficient
    a = G^T P G + r, so the objective f(da) = a da^2 + max_i (c_i - 2 s_i da) is convex,
    its minimiser lies in [min s_i / a, max s_i / a] and its subgradient is monotone:
    bisection on the subgradient shrinks that interval by 2^-iters. The subgradient's
    sign needs the slope of one active line only, found by two plain reductions
    (max of the lines, then the largest s among those attaining it), not an argmax,
    which is several times slower on CPU.

    Returns:
        (da, bound): the correction and the exact max of the objective over Z at da,
        an upper bound of the cost whatever the accuracy of da. Tests hold the bound
        against ``min_max_dual``, the exact optimum.
    """
    a, s, c = _min_max_terms(verts, g_vec, p, r)

    def active(x, right: bool):
        """(E(x), s of the active line continuing to the right (the smallest s) or left)."""
        val = c - 2 * s * x
        m = jnp.max(val)
        on = val >= m
        return m, (jnp.min(jnp.where(on, s, jnp.inf)) if right else jnp.max(jnp.where(on, s, -jnp.inf)))

    lo = jnp.clip(jnp.min(s) / a, -limit, limit)
    hi = jnp.clip(jnp.max(s) / a, -limit, limit)

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        right = a * mid > active(mid, False)[1]  # every subgradient at mid is positive
        return jnp.where(right, lo, mid), jnp.where(right, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, body, (lo, hi))
    # Polish: the minimiser is the vertex of an active piece (da = s_i / a) or the kink
    # of the two lines active at the bracket's ends, (c_i - c_j) / (2 (s_i - s_j)).
    # Recomputing it from those lines makes da exact and gives it a useful gradient
    # (implicit differentiation of the optimality condition; the bisection's own
    # iterates carry none). c of an active line at x is E(x) + 2 s x.
    lo, hi = jax.lax.stop_gradient(lo), jax.lax.stop_gradient(hi)
    e_lo, s_lo = active(lo, True)
    e_hi, s_hi = active(hi, False)
    # One line active at both ends: the minimiser is its vertex. A polygon cut by a strip has
    # vertices repeated to round-off (every face the strip passes through the crossing
    # point), so "the same line" is a slope equal to round-off, not bit for bit: the kink of
    # two such copies is 0 / 0, and the guard below then returned the midpoint, whose
    # gradient is zero (tests/test_sets.py::test_min_max_gradient_with_repeated_vertices; it moved
    # the literal loop's tuning gradient 20 %).
    ds = s_hi - s_lo
    same = jnp.abs(ds) <= 1e-9 * jnp.maximum(jnp.abs(s_lo), jnp.abs(s_hi))
    kink = (e_hi + 2 * s_hi * hi - e_lo - 2 * s_lo * lo) / (2 * jnp.where(same, 1.0, ds))
    da = jnp.where(same, s_hi / a, kink)
    # guard: fall back to the bracket midpoint if round-off put the formula outside it
    mid = 0.5 * (lo + hi)
    da = jnp.where((da >= lo - 1e-12 * (1 + jnp.abs(lo))) & (da <= hi + 1e-12 * (1 + jnp.abs(hi))), da, mid)
    da = jnp.clip(da, -limit, limit)
    return da, a * da**2 + jnp.max(c - 2 * s * da)


def min_max_dual(verts, g_vec, p, r):
    """The exact optimum of (17), by duality: the reference ``min_max_correction`` is
    tested against (O(K^2), slower on CPU than the bisection).

    min_da max_i (a da^2 - 2 s_i da + c_i) = max over the simplex of
    lambda . c - (lambda . s)^2 / a (Sion), a concave function of the point
    (lambda . s, lambda . c) of the hull of {(s_i, c_i)} that increases with the second
    coordinate, so its maximum lies on a segment between two of the points. Each
    segment's maximiser is in closed form.

    Returns:
        (da, value): the minimiser (lambda . s) / a and the optimal value.
    """
    a, s, c = _min_max_terms(verts, g_vec, p, r)
    ds = s[:, None] - s[None, :]  # segment from point j (lambda = 0) to point i (lambda = 1)
    dc = c[:, None] - c[None, :]
    safe = jnp.where(ds != 0, ds, 1.0)
    lam = jnp.where(ds != 0, jnp.clip((a * dc / (2 * safe) - s[None, :]) / safe, 0.0, 1.0), 0.0)
    s_bar = s[None, :] + lam * ds
    dual = c[None, :] + lam * dc - s_bar * s_bar / a
    best = jnp.max(dual)
    return jnp.max(jnp.where(dual >= best, s_bar, -jnp.inf)) / a, best


def computed_torque(arm_nom: Arm, soil: Soil, kc_nom, q_hat, qd_hat, acc, payload_nom, qd_soil=None):
    """(3,) torque of (7): D^(q^) a + N^(q^, qd^) + tau_L^(q^, qd^), nominal parameters.
    ``qd_soil``: the joint rates the soil-force estimate takes its direction from (default
    qd^, the paper; the plan's, ``SoilFeedforward.PLAN``)."""
    d = dyn.mass_matrix(arm_nom, q_hat, payload_nom)
    n = dyn.bias_forces(arm_nom, q_hat, qd_hat, payload_nom)
    tl = soil_mod.load_torque(arm_nom, soil, q_hat, qd_hat if qd_soil is None else qd_soil, kc_nom)
    return d @ acc + n + tl


def pd_torque(arm_nom: Arm, q_meas, e, e_dot, kp_t, kd_t, payload_nom):
    """(3,) plain PD with gravity compensation (Koivo et al. 1996): G^(q) + Kp e + Kd e_dot."""
    return dyn.gravity(arm_nom, q_meas, payload_nom) + kp_t * e + kd_t * e_dot


def correction_minmax(verts, gam, p, r, limit):
    """The paper's delta_a (17) per joint, inside +- limit (a scalar or per joint), and the
    guaranteed cost bound it attains."""
    limit = jnp.broadcast_to(limit, (verts.shape[0],))
    return jax.vmap(min_max_correction, (0, 0, 0, 0, None, 0))(verts, gam, p, r, 24, limit)


def correction_none(verts, gam, p, r, limit):
    """ctc: no correction; the cost bound is the worst x' P x over the predicted set."""
    return jnp.zeros(verts.shape[0], verts.dtype), jnp.max(jnp.einsum("jki,jil,jkl->jk", verts, p, verts), axis=-1)


