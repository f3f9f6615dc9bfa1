"""The a-priori tube of the two-rate loop and the tube method of Omega_eta.

The two-rate loop is, exactly, a linear system per joint driven by the
commanded-minus-realised acceleration m = a - qdd, the angle noise n and delta_a.
With e = theta_d - q, the inner observer's error eps = (th - q, thd - qd) after its
correction at substep i, and a_i = qdd_d,i + Kp (e_i - eps0_i) + Kv (ed_i - eps1_i) + da:

    (e, ed)_{i+1} = F (e, ed)_i - G (Kp (e_i - eps0_i) + Kv (ed_i - eps1_i) + da) + u_i + d_i
    eps_{i+1}     = A_o eps_i + K_o u_i + b_n n_{i+1}

F = [[1, dt], [0, 1]], G = (dt^2/2, dt), u_i = (int (dt - s) m ds, int m ds) over substep
i, d_i the plan's own one-substep remainder (known), and (A_o, K_o, b_n) the observer's
matrices (``exjax.observer``). Nothing is linearised: every nonlinearity is inside m.
With |m| <= M_i per substep, |n| <= N and |da| <= D_k, the l1 norms of the impulse
responses bound |e|, |ed| at every 1 ms instant (a peak-to-peak bound, attained by
sign-matched inputs): the a-priori tube, known before any sample runs.

M is the mismatch bound of the Omega_eta method (docs/estimator.md), whose premise the
loop checks at every substep; delta_a's bound comes from the information sets, which
lie inside the design model's reach. The loop checks the tube itself at every substep
(``tube_ratio``), so a wrong premise shows as a tube violation, not only as a premise
violation.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from exjax import observer as obs_mod

WRAP_ALLOWANCE = 1.2  # on delta_a's bound: the stored sets may exceed the exact reach by the
# template's wrapping (studies.tightness: e_dot width ratio <= 1.12); checked at run time


class TubeDiverged(ValueError):
    """delta_a's bound and the tube do not settle on a fixed point: no a-priori tube exists
    for these gains (the loop still runs; the guarantee then has no a-priori bound)."""


class Tube(NamedTuple):
    """The a-priori tube of the two-rate loop (all per joint, last axis 3).

    e, edot: (S + 1, 3) bounds on |e|, |e_dot| at every 1 ms instant [rad, rad/s].
    da: (n, 3) bound on |delta_a| per control period [rad/s^2].
    set_box: (n, 3, 2) bound on the information sets' |e|, |e_dot| at the control steps.
    iterations: passes of the delta_a <-> tube recursion until it settled.
    """

    e: np.ndarray
    edot: np.ndarray
    da: np.ndarray
    set_box: np.ndarray
    iterations: int


def loop_matrices(kp, kv, alpha, beta, dt):
    """(T (4, 4), B_u (4, 2), b_da (4,), b_n (4,)) of one joint's exact substep recursion."""
    f = np.array([[1.0, dt], [0.0, 1.0]])
    g = np.array([dt**2 / 2, dt])
    k = np.array([kp, kv])
    a_o, k_o, b_n = obs_mod.matrices(alpha, beta, dt)
    t = np.zeros((4, 4))
    t[:2, :2] = f - np.outer(g, k)
    t[:2, 2:] = np.outer(g, k)
    t[2:, 2:] = a_o
    b_u = np.vstack([np.eye(2), k_o])
    return t, b_u, np.concatenate([-g, [0.0, 0.0]]), np.concatenate([[0.0, 0.0], b_n])


def _powers(t, rel_tol=1e-15, max_len=20000):
    p = [np.eye(4)]
    while np.linalg.norm(p[-1], 2) > rel_tol and len(p) < max_len:
        p.append(t @ p[-1])
    return np.stack(p)


def _conv(taps, x):
    """y_i = sum_{l>=0} taps_l x_{i-l}, causal, len(y) = len(x)."""
    return np.convolve(x, taps)[: x.shape[0]]


class LoopTaps(NamedTuple):
    """Per joint, the l1 taps of the exact recursion and its input-independent terms."""

    g_u: list  # per joint, (L, 2): bound on |c . T^l B_u u| per unit |m| (c = e, e_dot)
    g_da: list  # per joint, (L, 2)
    fixed: np.ndarray  # (S + 1, 3, 2): initial set, noise and the plan's known remainder


def loop_taps(kp, kv, alpha, beta, dt, s_len, noise, d_sub, x0_box, epsp0):
    """Taps of the exact substep recursion for e, e_dot, and the terms that do not depend
    on M or delta_a. d_sub (S, 3, 2) the plan's known remainder (signed), x0_box (3, 2)
    the initial set's half-widths, epsp0 (3, 2) the observer's first predicted error."""
    g_u, g_da = [], []
    fixed = np.zeros((s_len + 1, 3, 2))
    _, k_o, _ = obs_mod.matrices(alpha, beta, dt)
    for j in range(3):
        t, b_u, b_da, b_n = loop_matrices(kp[j], kv[j], alpha, beta, dt)
        p = _powers(t)  # (L, 4, 4)
        length = p.shape[0]
        rows = p[:, :2, :]  # (L, 2, 4): c . T^l for c = e, e_dot
        g_u.append(np.abs(rows @ b_u[:, 0]) * dt**2 / 2 + np.abs(rows @ b_u[:, 1]) * dt)
        g_da.append(np.abs(rows @ b_da))
        # the plan's remainder d_i enters (e, e_dot) at instant i + 1: exact signed response
        d_resp = np.stack([_conv(p[:, c, 0], d_sub[:, j, 0]) + _conv(p[:, c, 1], d_sub[:, j, 1]) for c in range(2)], 1)
        n_cum = np.cumsum(np.abs(rows @ b_n), axis=0)  # n_0 .. n_i reach instant i
        n_term = noise[j] * n_cum[np.minimum(np.arange(s_len + 1), length - 1)]
        # initial state (x0, K_o eps_p0 + b_n n_0); its noise part is in n_term
        init = np.abs(rows[:, :, :2]) @ x0_box[j] + np.abs(rows[:, :, 2:] @ k_o) @ epsp0[j]
        init = np.concatenate([init, np.zeros((max(s_len + 1 - length, 0), 2))])[: s_len + 1]
        fixed[:, j] = init + n_term + np.abs(np.concatenate([np.zeros((1, 2)), d_resp]))
    return LoopTaps(g_u, g_da, fixed)


def loop_bounds(taps: LoopTaps, m_sub, da_sub):
    """(S + 1, 3, 2) bounds on |e|, |e_dot| at the instants 0..S given |m| <= m_sub (S, 3)
    and |da| <= da_sub (S, 3): inputs of substep i reach instant i + 1 + l through T^l."""
    out = taps.fixed.copy()
    for j in range(3):
        for c in range(2):
            out[1:, j, c] += _conv(taps.g_u[j][:, c], m_sub[:, j]) + _conv(taps.g_da[j][:, c], da_sub[:, j])
    return out


def lumped_taps(kp, kv, dt, n_quad: int = 32, rel_tol: float = 1e-15, max_len: int = 20000):
    """(L, 2) taps int_{l dt}^{(l+1) dt} |c . expm(A s) B| ds (c = e, e_dot) of the design model
    (8), e_dd = -Kp e - Kv e_dot + (eta - da), by midpoint quadrature on n_quad points per
    substep inflated by 1e-3 (far above the quadrature error of these smooth responses),
    and (L, 2, 2) |expm(A l dt)| for the initial set; L where ||expm(A l dt)|| < rel_tol."""
    import scipy.linalg

    a = np.array([[0.0, 1.0], [-kp, -kv]])
    p = [np.eye(2)]
    sub = scipy.linalg.expm(a * dt)
    while np.linalg.norm(p[-1], 2) > rel_tol and len(p) < max_len:
        p.append(sub @ p[-1])
    length = len(p)
    half = scipy.linalg.expm(a * dt / (2 * n_quad))
    step = half @ half
    e = [half]  # expm(A s) at the midpoints s = (k + 1/2) dt / n_quad
    for _ in range(length * n_quad - 1):
        e.append(step @ e[-1])
    e = np.stack(e)
    h = np.abs(e[:, :, 1]).reshape(length, n_quad, 2).sum(axis=1) * dt / n_quad * (1 + 1e-3)
    return h, np.abs(np.stack(p))


def lumped_bounds(taps, init, x0_box, u_sub):
    """(S + 1, 3, 2) bounds on |e|, |e_dot| of (8) with |eta - da| <= u_sub (S, 3) per substep."""
    s_len = u_sub.shape[0]
    out = np.zeros((s_len + 1, 3, 2))
    for j in range(3):
        h, p = taps[j], init[j]
        idx = np.minimum(np.arange(s_len + 1), p.shape[0] - 1)
        out[:, j] = np.abs(p[idx]) @ x0_box[j] * (np.arange(s_len + 1) < p.shape[0])[:, None]
        for c in range(2):
            out[1:, j, c] += _conv(h[:, c], u_sub[:, j])
    return out


def _fixed_inputs(cfg, q, qd, qdd):
    """(noise (3,), the initial set's half-widths x0_box (3, 2), the plan's known one-substep
    remainder d_sub (S, 3, 2)): the inputs of the exact recursion that do not depend on M or
    delta_a (``compute`` and ``split`` share them)."""
    ns = cfg.n_sub
    s_len, dt = cfg.n_steps * ns, cfg.ts / ns
    q, qd, qdd = (np.asarray(a, float) for a in (q, qd, qdd))
    d_sub = np.stack([q[1:] - q[:-1] - dt * qd[:-1] - dt**2 / 2 * qdd[:-1],
                      qd[1:] - qd[:-1] - dt * qdd[:-1]], axis=-1)[:s_len]
    x0_box = np.tile([np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)], (3, 1))
    return np.full(3, np.deg2rad(cfg.noise_deg)), x0_box, d_sub


def compute(cfg, q, qd, qdd, m_per, eta_per, eps_p0, kp, kv, r, phi, gam, b_s, p_blocks, max_iter: int = 50):
    """The a-priori tube (``Tube``) of the two-rate loop, host-side NumPy: at every instant
    the smaller of the exact recursion's bound (driven by M, the noise and delta_a) and the
    design model's (driven by Omega_eta and delta_a).

    q, qd, qdd (S + 1, 3): the plan on the substep grid; m_per (n, 3): the mismatch bound
    M per period; eta_per (n, 3): Omega_eta's half-width per period (the sets' W);
    eps_p0 (3, 2): bound on the observer's first predicted error; kp, kv, r (3,);
    phi, gam, b_s: the design model (14) per joint (``control.design_model``); p_blocks (3, 2, 2).
    """
    n, ns = cfg.n_steps, cfg.n_sub
    s_len, dt = n * ns, cfg.ts / ns
    noise, x0_box, d_sub = _fixed_inputs(cfg, q, qd, qdd)
    taps = loop_taps(kp, kv, cfg.observer_alpha, cfg.observer_beta, dt, s_len, noise, d_sub, x0_box, eps_p0)
    m_sub = np.repeat(np.asarray(m_per, float), ns, axis=0)
    eta_sub = np.repeat(np.asarray(eta_per, float), ns, axis=0)
    lumped = [lumped_taps(kp[j], kv[j], dt) for j in range(3)]
    phi, gam, b_s, p_blocks = (np.asarray(a, float) for a in (phi, gam, b_s, p_blocks))
    pg = np.einsum("jab,jb->ja", p_blocks, gam)
    a_coef = np.einsum("ja,ja->j", gam, pg) + np.asarray(r, float)
    lever = np.abs(np.einsum("jab,ja->jb", phi, pg))  # |Phi^T P G|
    w_pg = np.abs(np.einsum("jqa,ja->jq", b_s, pg)).mean(axis=1) * cfg.ts  # int |P G . b(s)| ds
    w_ext = np.abs(b_s).mean(axis=1) * cfg.ts  # (3, 2): int |b(s)| ds per component

    def set_boxes(e_tube, da):
        """The sets lie in the design model's reach (a box through |Phi|), their e within
        the strip around a measurement of a state inside the tube (|e| <= E + 2 N)."""
        box = np.zeros((n, 3, 2))
        cur = np.array(x0_box, float)
        for k in range(n):
            cur[:, 0] = np.minimum(cur[:, 0], e_tube[k * ns] + 2 * noise)
            box[k] = cur
            cur = np.einsum("jab,jb->ja", np.abs(phi), cur) + w_ext * eta_per[k][:, None] + np.abs(gam) * da[k][:, None]
        return box

    def da_bound(box):
        """delta_a lies in the bisection's bracket [min, max] of z . P G / (G^T P G + r)
        over the predicted set Phi Omega_r + W (``control.min_max_correction``)."""
        if cfg.controller != "paper":
            return np.zeros((n, 3))
        out = WRAP_ALLOWANCE * (np.einsum("jb,kjb->kj", lever, box) + w_pg * eta_per) / a_coef
        return np.minimum(out, cfg.da_limit)

    da = np.zeros((n, 3))
    for it in range(1, max_iter + 1):
        da_sub = np.repeat(da, ns, axis=0)
        # two valid bounds under their premises: the exact recursion driven by M, and the
        # design model (8) driven by Omega_eta; the smaller one at every instant
        bounds = np.minimum(loop_bounds(taps, m_sub, da_sub),
                            lumped_bounds([t[0] for t in lumped], [t[1] for t in lumped], x0_box, eta_sub + da_sub))
        box = set_boxes(bounds[:, :, 0], da)
        da_n = da_bound(box)
        if np.all(da_n <= da):  # the bounds used imply themselves: a valid tube
            return Tube(e=bounds[:, :, 0], edot=bounds[:, :, 1], da=da, set_box=box, iterations=it)
        da = np.maximum(da_n, da * 1.0001)
    raise TubeDiverged(f"the a-priori tube did not settle in {max_iter} passes (delta_a's bound keeps growing)")


def split(cfg, tb: Tube, q, qd, qdd, m_per, eta_per, eps_p0, kp, kv) -> list:
    """Where the tube's width comes from: per joint, at the instant of its largest |e|, each
    of the two bounds ``compute`` takes the smaller of, split into its inputs' parts. Both
    bounds are sums of non-negative terms, one per input, so the parts add up to the bound
    exactly. Arguments as ``compute``'s; tb its result. Also the l1 gains per unit input,
    times Kp: the recursion's from m (the inner observer's lag amplifies it) and the design
    model's from eta (critically damped at the defaults: its impulse response is >= 0, so a
    constant eta at its bound attains the gain, 1/Kp; 1.001/Kp by the quadrature's inflation)."""
    n, ns = cfg.n_steps, cfg.n_sub
    s_len, dt = n * ns, cfg.ts / ns
    noise, x0_box, d_sub = _fixed_inputs(cfg, q, qd, qdd)
    m_sub, eta_sub, da_sub = (np.repeat(np.asarray(a, float), ns, axis=0) for a in (m_per, eta_per, tb.da))
    eps_p0, zero = np.asarray(eps_p0, float), np.zeros_like(m_sub)

    def rec(noise_=0 * noise, d_=0 * d_sub, x0_=0 * x0_box, e0_=0 * eps_p0, m_=zero, da_=zero):
        taps = loop_taps(kp, kv, cfg.observer_alpha, cfg.observer_beta, dt, s_len, noise_, d_, x0_, e0_)
        return loop_bounds(taps, m_, da_)[:, :, 0], taps

    lumped = [lumped_taps(kp[j], kv[j], dt) for j in range(3)]

    def design(x0_=0 * x0_box, u=zero):
        return lumped_bounds([t[0] for t in lumped], [t[1] for t in lumped], x0_, u)[:, :, 0]

    rec_parts = {"initial set and observer start": rec(x0_=x0_box, e0_=eps_p0)[0], "noise": rec(noise_=noise)[0],
                 "plan's remainder": rec(d_=d_sub)[0], "mismatch M": rec(m_=m_sub)[0], "delta_a": rec(da_=da_sub)[0]}
    des_parts = {"initial set": design(x0_=x0_box), "Omega_eta": design(u=eta_sub), "delta_a": design(u=da_sub)}
    _, taps = rec()
    out = []
    for j in range(3):
        i = int(np.argmax(tb.e[:, j]))
        k = min(max(i - 1, 0) // ns, n - 1)  # the period of the substep that reaches instant i
        r = {name: float(v[i, j]) for name, v in rec_parts.items()}
        d = {name: float(v[i, j]) for name, v in des_parts.items()}
        out.append(dict(t_peak_s=i * dt, tube_e=float(tb.e[i, j]), recursion=r, recursion_total=sum(r.values()),
                        design=d, design_total=sum(d.values()),
                        active="design model (8)" if sum(d.values()) <= sum(r.values()) else "exact recursion",
                        m_bound=float(np.asarray(m_per)[k, j]), eta_halfwidth=float(np.asarray(eta_per)[k, j]),
                        eta_halfwidth_max=float(np.asarray(eta_per)[:, j].max()),
                        gain_m_to_e_x_kp=float(taps.g_u[j][:, 0].sum() * kp[j]),
                        gain_eta_to_e_x_kp=float(lumped[j][0][:, 0].sum() * kp[j])))
    return out


def apriori_factors(tube_max, halfwidth_max, kp, apriori_ratio, eta_ratio_peak) -> dict:
    """The a-priori ratio as three exact factors (``studies.tube_budget``): the tube's peak over
    Omega_eta's largest half-width / Kp (what the tube's own step adds: 1.001 and delta_a's share
    where the design model's bound is the smaller and critically damped), Omega_eta's peak ratio, and the largest
    |eta| found over Kp x the worst |e| found (the realised eta's peak not sustained)."""
    step = tube_max * kp / halfwidth_max
    return dict(tube_step=step, eta_halfwidth_ratio_peak=eta_ratio_peak,
                realised_eta_over_kp_e=apriori_ratio / (step * eta_ratio_peak))
