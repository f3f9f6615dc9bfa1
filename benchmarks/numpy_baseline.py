"""The straightforward per-sample NumPy loop a user would otherwise write: the same
plant (RK4 substeps), measurement, information sets, min-max and computed torque as
``exjax.simulate.rollout`` (single-rate or two-rate), one sample at a time, written independently.

It reads only data from the exjax model (desired path, Omega_eta supports, template
directions); every formula is re-derived here. ``tests/test_numpy_reference.py`` checks
that both agree over the first steps of a dig, so the speed-up is between two
implementations of the same computation.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg


def unit(a):
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def perp(v):
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


class Plant:
    def __init__(self, arm, soil, knots_x):
        g = lambda a: np.asarray(a, float)  # noqa: E731
        self.l, self.m, self.inertia = g(arm.length), g(arm.mass), g(arm.inertia)
        self.d, self.off = g(arm.com_dist), g(arm.com_angle)
        self.bv, self.bc, self.bs, self.grav = (g(arm.viscous), g(arm.coulomb), float(arm.coulomb_speed),
                                                float(arm.gravity))
        self.zg, self.b, self.psi = float(soil.ground_z), float(soil.width), float(soil.psi)
        self.hw, self.veps = float(soil.depth_smoothing), float(soil.speed_eps)
        self.vol, self.delta = float(soil.bucket_volume), float(soil.contact_length)
        self.kx = g(knots_x)

    def geometry(self, q):
        a = np.cumsum(q)
        joints = np.vstack([np.zeros(2), np.cumsum(self.l[:, None] * unit(a), axis=0)])
        com = joints[:3] + self.d[:, None] * unit(a + self.off)
        jv = np.zeros((3, 2, 3))
        for i in range(3):
            for k in range(i + 1):
                jv[i, :, k] = perp(com[i] - joints[k])
        jtip = np.stack([perp(joints[3] - joints[k]) for k in range(3)], axis=1)
        return a, joints, com, jv, jtip

    def intake(self, tip, v, h, rho, front, ms):
        """Soil entering the bucket and the cut front's speed: the teeth's advance toward the
        machine (-x) past the front, a logistic step of the depth's smoothing width, and the
        fill stopping linearly over the bucket's last 5 %."""
        adv = max(-v[0], 0.0) * 0.5 * (1.0 + np.tanh(0.5 * (front - tip[0]) / self.hw))
        fill = min(max((1.0 - ms / (rho * self.vol)) / 0.05, 0.0), 1.0)
        return rho * self.b * h * adv * fill, -adv

    def derivative(self, q, qd, ms, tau, kc_k, rho_k, front=0.0, shear=None):
        """(qdd, dm/dt, tau_L, D, N, h, dfront/dt, dshear/dt); shear None: the fading
        quasi-static force, else the elastic contact's state (its rate is 0 for None)."""
        a, joints, com, jv, jtip = self.geometry(q)
        m = self.m.copy()
        m[2] += ms
        dmat = sum(m[i] * jv[i].T @ jv[i] for i in range(3))
        for i in range(3):
            w = np.zeros(3)
            w[: i + 1] = 1.0
            dmat += self.inertia[i] * np.outer(w, w)
        om2 = np.cumsum(qd) ** 2
        seg = -(self.l * om2)[:, None] * unit(a)
        acc = np.cumsum(seg, axis=0) - seg - (self.d * om2)[:, None] * unit(a + self.off)
        cor = sum(m[i] * jv[i].T @ acc[i] for i in range(3))
        grav = self.grav * sum(m[i] * jv[i][1] for i in range(3))
        fric = self.bv * qd + self.bc * np.tanh(qd / self.bs)
        tip, v = joints[3], jtip @ qd
        x = self.hw * np.logaddexp(0.0, (self.zg - tip[1]) / self.hw)  # cut depth h
        kc = np.interp(tip[0], self.kx, kc_k)
        rho = np.interp(tip[0], self.kx, rho_k)
        if shear is None:
            dvec, shear_dot = -v / np.sqrt(v @ v + self.veps**2), np.zeros(2)
        else:  # Dahl: the force's direction state, held at rest, |shear| <= 1
            dvec, shear_dot = -shear, (v - np.sqrt(v @ v + 1e-8) * shear) / self.delta
        ft = kc * self.b * x
        f_soil = ft * dvec + self.psi * ft * np.array([-dvec[1], dvec[0]])
        tl = -jtip.T @ f_soil
        qdd = np.linalg.solve(dmat, tau - tl - cor - grav - fric)
        ms_dot, front_dot = self.intake(tip, v, x, rho, front, ms)
        return qdd, ms_dot, tl, dmat, cor + grav + fric, x, front_dot, shear_dot

    def soil_torque(self, q, qd, kc):
        _, joints, _, _, jtip = self.geometry(q)
        tip, v = joints[3], jtip @ qd
        h = self.hw * np.logaddexp(0.0, (self.zg - tip[1]) / self.hw)
        dvec = -v / np.sqrt(v @ v + self.veps**2)
        ft = kc * self.b * h
        return -jtip.T @ (ft * dvec + self.psi * ft * np.array([-dvec[1], dvec[0]]))


def template_vertices(normals, h):
    n2 = np.roll(normals, -1, axis=0)
    det = normals[:, 0] * n2[:, 1] - normals[:, 1] * n2[:, 0]
    h2 = np.roll(h, -1)
    return np.stack([(h * n2[:, 1] - h2 * normals[:, 1]) / det, (normals[:, 0] * h2 - n2[:, 0] * h) / det], -1)


def clip_strip(normals, h, lo, hi):
    """Clip of the template polygon by lo <= e <= hi, then supports (None if empty)."""
    poly = clip_polygon(template_vertices(normals, h), lo, hi)
    return None if len(poly) == 0 else (poly @ normals.T).max(axis=0)


def clip_polygon(poly, lo, hi):
    """Sutherland-Hodgman clip of a convex polygon (ordered vertices (K, 2)) by lo <= e <= hi."""
    poly = list(poly)
    for sign, bound in ((1.0, hi), (-1.0, -lo)):
        out = []
        for i in range(len(poly)):
            p, r = poly[i], poly[(i + 1) % len(poly)]
            fp, fr = sign * p[0] - bound, sign * r[0] - bound
            if fp <= 0:
                out.append(p)
            if fp * fr < 0:
                out.append(p + fp / (fp - fr) * (r - p))
        poly = out
        if not poly:
            break
    return np.asarray(poly).reshape(-1, 2)


def min_max(verts, g, p, r):
    """Exact minimiser by enumeration: the optimum of a da^2 + max_i(c_i - 2 s_i da) is a
    piece's vertex s_i / a or a crossing of two lines; evaluate all of them."""
    a = g @ p @ g + r
    s = verts @ (p @ g)
    c = np.einsum("ki,ij,kj->k", verts, p, verts)
    ds = s[:, None] - s[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        kinks = ((c[:, None] - c[None, :]) / (2 * ds))[ds != 0]
    cand = np.concatenate([s / a, kinks])
    f = a * cand**2 + np.max(c[None, :] - 2 * s[None, :] * cand[:, None], axis=1)
    da = cand[np.argmin(f)]
    return da, a * da**2 + np.max(c - 2 * s * da)


def numpy_rollout(model, kc_k, rho_k, noise, x0, n_steps=None, n_sub=10, ts=0.1, two_rate=False, elastic=False,
                  contact_length=None, rate_strip=False, rate_windows=(2, 3, 5, 8, 12, 18, 27, 40, 60, 99),
                  soil_shift=False):
    """The 'paper' controller, one sample, single-rate or two-rate.

    Single-rate: noise (n_steps, 3) [rad], the torque held over the period. Two-rate
    (``two_rate``): noise (n_steps, n_sub, 3), one angle sample per substep; an alpha-beta
    observer and computed torque at every substep, the payload estimated along the
    observer's path with the nominal density (explicit Euler), the estimator on the
    period's first sample and the design model (A_d, B_d) of the model. Two-rate here means
    the default's payload_estimate = "estimated" (the plan's payload is not implemented).
    ``elastic``: the plant's elastic soil contact (A58), else the fading quasi-static force;
    ``contact_length``: the sample's (A59; default the model's). ``rate_strip`` (A61): after each
    period the prediction is clipped to the e_dot interval that the period's angle samples give,
    re-derived here as a running recursion of the known terms along the substeps and a
    Sutherland-Hodgman clip with the coordinates swapped. With it (A63, as the loop's
    ``depth_samples``) the soil part of the period's M takes the largest depth the samples
    allow (each sample's teeth height less |dz/dq| delta + delta' R delta / 2, R the reaches
    from joint max(i, k) to the teeth) and the largest depth the observer's estimate had, in
    place of the envelope's. ``soil_shift`` (A71, with ``rate_strip``): the computed torque's soil
    estimate as a known shift, s = D_h^-1 tl^ at every substep; where that M' is tighter, the payload
    and rigid-body parts at max |a + s|, no part for the estimate's depth, B_d of -s added (scipy's
    expm of the input held over each substep) and A61's known terms under a + s.

    Returns q (n, 3), delta_a (n, 3), cost_bound (n, 3), set supports (n, 3, M).
    """
    g = lambda a: np.asarray(a, float)  # noqa: E731
    true = Plant(model.arm_nom, model.soil, model.knots_x)
    if contact_length is not None:
        true.delta = float(contact_length)
    nom = Plant(model.arm_nom, model.ctrl.soil, model.knots_x)
    ref_q, ref_qd, ref_qdd = g(model.ref.q), g(model.ref.qd), g(model.ref.qdd)
    m_nom, d_shift, w_sup = g(model.ref.payload), g(model.ref.d_shift), g(model.est.w_support)
    normals, gam, phi = g(model.est.normals), g(model.est.gam), g(model.est.phi)
    kp, kv, r = g(model.ctrl.gains.kp), g(model.ctrl.gains.kv), g(model.ctrl.gains.r)
    gn = model.ctrl.gains
    pb = [np.array([[a, b], [b, c]]) for a, b, c in zip(g(gn.p11), g(gn.p12), g(gn.p22))]
    nz, lim = g(model.ctrl.noise), g(model.ctrl.torque_limit)
    alpha, beta, rho_nom = g(model.ctrl.obs_alpha), g(model.ctrl.obs_beta), float(model.ctrl.rho_nom)
    kc_nom = float(model.ctrl.kc_nom)
    b = model.bounds
    mis, post_c, post_g, post_s = g(b.mismatch_bound), g(b.post_const), g(b.post_gain), g(b.post_soil)
    cells = [g(x) for x in b.post_payload]  # A70: the payload part per cell of true payloads
    depth_env, e1_stated = g(b.depth_bound), g(b.premise_scale)[1]
    reach = np.array([true.l[m:].sum() for m in range(3)])  # from joint m to the teeth
    r_mat = reach[np.maximum.outer(np.arange(3), np.arange(3))]
    eta_lo, eta_hi = g(b.eta_lo), g(b.eta_hi)
    # the design model's input response b(s) = expm(A (Ts - s)) B at 400 midpoints, by scipy
    mids = (np.arange(400) + 0.5) * ts / 400
    b_mid = [np.array([scipy.linalg.expm(np.array([[0.0, 1.0], [-p_, -v_]]) * (ts - s_))[:, 1] for s_ in mids])
             for p_, v_ in zip(kp, kv)] if two_rate else None
    n_steps = n_steps or d_shift.shape[0]
    noise = noise if two_rate else noise[:, None, :]
    q, qd, ms = ref_q[0] - x0[:, 0], ref_qd[0] - x0[:, 1], 0.0
    front = true.geometry(q)[1][3][0]  # the cut front starts at the teeth
    shear = np.zeros(2)  # the elastic contact starts unloaded
    h_pred = [g(model.est.init_support[j]) for j in range(3)]
    dt = ts / n_sub
    # the inner observer starts on the plan, one substep before t = 0
    th, thd, a_prev, m_hat = ref_q[0] - dt * ref_qd[0], ref_qd[0] - dt * ref_qdd[0], ref_qdd[0], 0.0
    front_hat = nom.geometry(th)[1][3][0]
    qs, das, bounds, sups = [], [], [], []
    for k in range(n_steps):
        i0 = k * n_sub
        q_meas = q + noise[k, 0]
        e_meas = ref_q[i0] - q_meas
        x_hat, h_r = np.zeros((3, 2)), []
        for j in range(3):
            lo_j, hi_j = e_meas[j] - nz[j], e_meas[j] + nz[j]
            hr = clip_strip(normals, h_pred[j], lo_j, hi_j)
            if hr is None:  # data contradict the bounds: restart from strip x predicted e_dot range
                v = template_vertices(normals, h_pred[j])[:, 1]
                box = np.array([[lo_j, v.min()], [hi_j, v.min()], [hi_j, v.max()], [lo_j, v.max()]])
                hr = (box @ normals.T).max(axis=0)
            h_r.append(hr)
            m4 = len(normals) // 4
            ext = (-hr[2 * m4], hr[0], -hr[3 * m4] * ts, hr[m4] * ts)  # normals (+-1, 0), (0, +-1/ts)
            x_hat[j] = 0.5 * (ext[0] + ext[1]), 0.5 * (ext[2] + ext[3])
        fb = kp * x_hat[:, 0] + kv * x_hat[:, 1]
        da, bnd = np.zeros(3), np.zeros(3)
        for j in range(3):
            c0 = 0.0 if two_rate else -gam[j] * fb[j] + d_shift[k, j]
            h0 = (template_vertices(normals, h_r[j]) @ phi[j].T + c0) @ normals.T
            h0 = h0.max(axis=0) + w_sup[k, j]
            da[j], bnd[j] = min_max(template_vertices(normals, h0), gam[j], pb[j], r[j])
            h_pred[j] = h0 - (normals @ gam[j]) * da[j]
        if not two_rate:
            q_hat, qd_hat = ref_q[i0] - x_hat[:, 0], ref_qd[i0] - x_hat[:, 1]
            tau = ctc(nom, q_hat, qd_hat, ref_qdd[i0] + fb + da, m_nom[i0], kc_nom, kc_k, rho_k)
        qs.append(q.copy())
        das.append(da)
        bounds.append(bnd)
        sups.append(np.stack(h_r))
        a_peak = np.zeros(3)  # the period's largest commanded |a| (A60)
        pv, pp, zms = np.zeros(3), np.zeros(3), []  # A61: sum of the known velocity and position terms
        a_peak_s, pv_s, pp_s, zms_s, s_all = np.zeros(3), np.zeros(3), np.zeros(3), [], []  # the same under a + s
        dep = np.zeros(2)  # A63: the period's largest true-depth bound and estimated depth
        m_used = []  # A70: the payloads the controller's model took
        for j in range(n_sub):
            i = i0 + j
            if two_rate:
                zms.append(ref_q[i] - (q + noise[k, j]) - pp)  # the sample, less the known terms so far
                zms_s.append(ref_q[i] - (q + noise[k, j]) - pp_s)
                th_p, thd_p = th + dt * thd + 0.5 * dt**2 * a_prev, thd + dt * a_prev  # alpha-beta predict
                res = q + noise[k, j] - th_p
                th, thd = th_p + alpha * res, thd_p + beta / dt * res
                a_prev = ref_qdd[i] + kp * (ref_q[i] - th) + kv * (ref_qd[i] - thd) + da
                a_peak = np.maximum(a_peak, np.abs(a_prev))
                # the payload swept along the observer's path: the plant's soil geometry, nominal density
                _, joints, _, _, jtip = nom.geometry(th)
                v_h = jtip @ thd
                h_h = true.hw * np.logaddexp(0.0, (true.zg - joints[3][1]) / true.hw)
                tau = np.clip(ctc(nom, th, thd, a_prev, m_hat, kc_nom, kc_k, rho_k), -lim, lim)
                m_used.append(m_hat)
                s_j = np.zeros(3)
                if soil_shift:  # A71: the acceleration the estimate's soil torque stands for, at D(th, m^)
                    d_h = nom.derivative(th, thd, m_hat, np.zeros(3), kc_k, rho_k)[3]
                    s_j = np.linalg.solve(d_h, nom.soil_torque(th, thd, kc_nom))
                s_all.append(s_j)
                a_peak_s = np.maximum(a_peak_s, np.abs(a_prev + s_j))
                dm_h, df_h = true.intake(joints[3], v_h, h_h, rho_nom, front_hat, m_hat)
                if rate_strip:  # A63, re-derived: the sample's box and the teeth's height
                    delta = nz + dt * (np.abs(thd) + e1_stated) + 0.5 * dt**2 * (np.abs(a_prev) + mis[k])
                    _, jm, _, _, jt_m = true.geometry(q + noise[k, j])
                    z_low = jm[3][1] - np.abs(jt_m[1]) @ delta - 0.5 * delta @ r_mat @ delta
                    dep = np.maximum(dep, [true.hw * np.logaddexp(0.0, (true.zg - z_low) / true.hw), h_h])
                m_hat, front_hat = m_hat + dt * dm_h, front_hat + dt * df_h
                pp = pp + dt * pv + (ref_q[i + 1] - ref_q[i] - dt * ref_qd[i]) - dt**2 / 2 * a_prev
                pv = pv + (ref_qd[i + 1] - ref_qd[i]) - dt * a_prev
                pp_s = pp_s + dt * pv_s + (ref_q[i + 1] - ref_q[i] - dt * ref_qd[i]) - dt**2 / 2 * (a_prev + s_j)
                pv_s = pv_s + (ref_qd[i + 1] - ref_qd[i]) - dt * (a_prev + s_j)

            def f(yy):
                qq, vv, mm, ff, ss = yy
                qdd, mdot, *_, fdot, sdot = true.derivative(qq, vv, mm, tau, kc_k, rho_k, ff, ss if elastic else None)
                return [vv, qdd, mdot, fdot, sdot]
            y = [q, qd, ms, front, shear]
            k1 = f(y)
            k2 = f([u + dt / 2 * w for u, w in zip(y, k1)])
            k3 = f([u + dt / 2 * w for u, w in zip(y, k2)])
            k4 = f([u + dt * w for u, w in zip(y, k3)])
            q, qd, ms, front, shear = (u + dt / 6 * (a + 2 * b + 2 * c + d) for u, a, b, c, d in zip(y, k1, k2, k3, k4))
        if two_rate:  # the estimator's Omega_eta for the period from the a it commanded (A60)
            s_all = np.asarray(s_all)
            for j in range(3):
                m_a = mis[k, j]
                # A70: a true payload in the cell [m_a, m_b] lies at most max(m_b - lo, hi - m_a) from
                # the model's payload in [lo, hi]; the part at that premise replaces the a-priori one
                gc, cc, prem, mc = cells[0][k][:, j], cells[1][k][:, j], cells[2][k], cells[3]
                near = np.minimum(prem, np.maximum(np.maximum(mc[1:] - min(m_used), max(m_used) - mc[:-1]), 0.0))

                def cand_at(acc, dep_):
                    def part(pr):
                        return (pr[:, None] * gc).max(axis=0) @ acc + (pr * cc).max()
                    c = post_c[k, j] + post_g[k, j] @ acc
                    if rate_strip and np.isfinite(depth_env[k]):
                        c -= np.maximum(depth_env[k] - dep_, 0.0) @ post_s[k, :, j]
                    return c - (1 - 1e-9) * (part(prem) - part(near))
                m_p = min(m_a, cand_at(a_peak, dep)) if np.isfinite(m_a) else m_a
                shift = soil_shift and np.isfinite(m_a) and min(m_a, cand_at(a_peak_s, [dep[0], 0.0])) < m_p
                if shift:  # A71: the soil estimate as a known shift
                    m_p = min(m_a, cand_at(a_peak_s, [dep[0], 0.0]))
                if m_p < m_a:
                    lo, hi = eta_lo[k, j] + (m_a - m_p), eta_hi[k, j] - (m_a - m_p)
                    proj = b_mid[j] @ normals.T  # (Q, M)
                    w = (np.maximum(lo * proj, hi * proj).sum(axis=0) * ts / len(b_mid[j])
                         + 1e-3 * max(-lo, hi) * np.abs(proj).sum(axis=0) * ts / len(b_mid[j]) + 1e-15)
                    if shift:  # the exact response to -s held over each substep, by scipy
                        a_c = np.array([[0.0, 1.0], [-kp[j], -kv[j]]])
                        big = np.zeros((3, 3))
                        big[:2, :2], big[1, 2] = a_c * dt, dt
                        held = scipy.linalg.expm(big)[:2, 2]
                        resp = sum(scipy.linalg.expm(a_c * (ts - (i + 1) * dt)) @ held * -s_all[i, j]
                                   for i in range(n_sub))
                        w = w + normals @ resp + (1e-9 * np.abs(s_all[:, j]).max() * np.abs(proj).sum(axis=0)
                                                  * ts / len(b_mid[j]))
                    h_pred[j] = h_pred[j] + (w - w_sup[k, j])
                if rate_strip:  # A61: e_dot at the period's end from pairs of the period's samples
                    zm, pv_j = (np.asarray(zms_s)[:, j], pv_s[j]) if shift else (np.asarray(zms)[:, j], pv[j])
                    b_ = n_sub - 1
                    ivals = [((zm[b_] - zm[b_ - L]) / (L * dt) + pv_j - (2 * nz[j] + 2e-12) / (L * dt)
                                  - m_p * dt * (L + 4) / 2,
                              (zm[b_] - zm[b_ - L]) / (L * dt) + pv_j + (2 * nz[j] + 2e-12) / (L * dt)
                                  + m_p * dt * (L + 4) / 2)
                             for L in rate_windows if L < n_sub]
                    lo_v, hi_v = max(v[0] for v in ivals), min(v[1] for v in ivals)
                    poly = clip_polygon(template_vertices(normals, h_pred[j])[:, ::-1], lo_v, hi_v)[:, ::-1]
                    if len(poly) and np.isfinite(lo_v) and np.isfinite(hi_v):
                        h_pred[j] = (poly @ normals.T).max(axis=0)
    return dict(q=np.array(qs), delta_a=np.array(das), cost_bound=np.array(bounds), set_support=np.array(sups))


def ctc(nom, q_hat, qd_hat, acc, payload, kc_nom, kc_k, rho_k):
    """Computed torque (7) on the nominal model: D(q^) a + N(q^, qd^) + tau_L^(q^, qd^)."""
    _, _, _, dmat, bias, *_ = nom.derivative(q_hat, qd_hat, payload, np.zeros(3), kc_k, rho_k)
    return dmat @ acc + bias + nom.soil_torque(q_hat, qd_hat, kc_nom)
