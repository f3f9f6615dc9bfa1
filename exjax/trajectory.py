"""Desired dig path and kinematic control, paper (9)-(13).

The paper's Figure 3 path is not available; the default dig (docs/assumptions.md A8)
approaches from above the ground, penetrates to the cut depth, drags toward the
machine at that depth, then curls and lifts out. Each leg is a minimum-jerk segment,
so position, velocity and acceleration of the tip are continuous.

Joint references come from the Tikhonov-regularised increments (11) with the diagonal
Gamma of (12), on a fine grid (1 ms by default). Velocity and acceleration are the
central first difference and the paper's second difference (13) of that grid.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from exjax import kinematics as kin
from exjax import soil as soil_mod
from exjax.config import MODES, Config  # noqa: F401  (the modes' names live in the leaf config)
from exjax.params import Arm, Soil



@dataclasses.dataclass(frozen=True)
class DigPath:
    """Waypoints of the tip [m] and the times [s] at which it reaches them (rest at each)."""

    times: tuple = (0.0, 2.5, 7.0, 10.0)
    points: tuple = ((6.6, -1.2), (6.2, -2.14), (4.4, -2.14), (4.0, -1.0))
    q_guess: tuple = (0.25, -1.35, -1.2)  # initial joint guess [rad] for the start pose

    def validate(self):
        t = np.asarray(self.times, float)
        p = np.asarray(self.points, float)
        if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0) or t[0] != 0.0:
            raise ValueError("path times must start at 0 and increase strictly")
        if p.shape != (len(t), 2) or not np.all(np.isfinite(p)):
            raise ValueError("path points must be finite (x, z) pairs, one per time")

    @property
    def duration(self) -> float:
        return float(self.times[-1])


def path_state(path: DigPath, t):
    """Tip position, velocity, acceleration (each (..., 2)) of the minimum-jerk path at t [s]."""
    times = jnp.asarray(path.times)
    pts = jnp.asarray(path.points)
    t = jnp.clip(t, times[0], times[-1])
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, len(path.times) - 2)
    t0, t1 = times[i], times[i + 1]
    dur = t1 - t0
    s = (t - t0) / dur
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    dblend = (30 * s**2 - 60 * s**3 + 30 * s**4) / dur
    ddblend = (60 * s - 180 * s**2 + 120 * s**3) / dur**2
    delta = pts[i + 1] - pts[i]
    blend, dblend, ddblend = (b[..., None] for b in (blend, dblend, ddblend))
    return pts[i] + blend * delta, dblend * delta, ddblend * delta


def paper_h_matrix(arm: Arm, q):
    """(2, 3) the paper's H of (10): rows (sum l sin alpha, ...), (sum l cos alpha, ...)."""
    a = kin.link_angles(q)
    ls = arm.length * jnp.sin(a)
    lc = arm.length * jnp.cos(a)
    rev = lambda v: jnp.cumsum(v[::-1])[::-1]  # noqa: E731  sum over j >= k
    return jnp.stack([rev(ls), rev(lc)])


def tikhonov_increment(arm: Arm, q, dx, dz, lam, gamma):
    """(3,) joint increments solving (H^T H + lambda Gamma) Theta = H^T F, paper (11).

    F = [-dx, dz] as in (10); gamma: (3,) the diagonal of Gamma (12).
    """
    h = paper_h_matrix(arm, q)
    f = jnp.stack([-dx, dz])
    lhs = h.T @ h + lam * jnp.diag(gamma)
    return jnp.linalg.solve(lhs, h.T @ f)


class JointReference(NamedTuple):
    """Desired joint trajectory on a uniform grid (n, 3) each, with the tip path it follows."""

    t: jnp.ndarray
    q: jnp.ndarray
    qd: jnp.ndarray
    qdd: jnp.ndarray
    tip_desired: jnp.ndarray  # (n, 2) the Cartesian path
    tip_ik: jnp.ndarray  # (n, 2) fk of the IK solution


def initial_pose(arm: Arm, path: DigPath, iters: int = 200):
    """Joint angles that put the teeth on the path's first point (damped Gauss-Newton)."""
    q = jnp.asarray(path.q_guess, dtype=float)
    target = jnp.asarray(path.points[0], dtype=float)

    def body(q, _):
        err = target - kin.tip_position(arm, q)
        j = kin.tip_jacobian(arm, q)
        dq = j.T @ jnp.linalg.solve(j @ j.T + 1e-9 * jnp.eye(2), err)
        return q + dq, None

    q, _ = jax.lax.scan(body, q, None, length=iters)
    return q


@functools.partial(jax.jit, static_argnums=(1, 4))
def solve_ik(arm: Arm, path: DigPath, gamma, lam: float = 1e-2, dt: float = 1e-3):
    """Run the regularised increments (11) along the path on a grid of step dt [s].

    The right-hand side is the increment of the desired tip position plus the tip's
    current deviation from the path (closed-loop IK), so regularisation does not
    accumulate into drift (docs/assumptions.md A9).
    """
    n = int(round(path.duration / dt))
    t = jnp.arange(n + 1) * dt
    p_des, _, _ = path_state(path, t)
    q0 = initial_pose(arm, path)
    gamma = jnp.asarray(gamma, dtype=float)

    def body(q, p_next):
        dp = p_next - kin.tip_position(arm, q)
        q = q + tikhonov_increment(arm, q, dp[0], dp[1], lam, gamma)
        return q, q

    _, qs = jax.lax.scan(body, q0, p_des[1:])
    q = jnp.concatenate([q0[None], qs])
    qd = jnp.gradient(q, dt, axis=0)
    # Paper (13) in the interior; the rest-to-rest path has zero acceleration at the ends.
    qdd_in = (q[:-2] - 2 * q[1:-1] + q[2:]) / dt**2
    qdd = jnp.concatenate([jnp.zeros((1, 3)), qdd_in, jnp.zeros((1, 3))])
    tip = jax.vmap(kin.tip_position, (None, 0))(arm, q)
    return JointReference(t=t, q=q, qd=qd, qdd=qdd, tip_desired=p_des, tip_ik=tip)


GAMMA_BOOM = 1000.0  # "wittingly large" gamma2 (paper 3.1)
GAMMA_HIGH = 100.0
GAMMA_LOW = 1.0


def mode_gamma(arm: Arm, path: DigPath, mode: str, lam: float = 1e-2, dt: float = 1e-3):
    """(3,) Gamma diagonal for a digging mode (paper 3.1).

    "bucket": gamma3 >> gamma4; "stick": gamma4 >> gamma3; "combined": the ratio
    gamma3/gamma4 is chosen by root finding (Brent, in log space) so that the peak angular
    accelerations (13) of stick and bucket are equal.
    """
    if mode == "bucket":
        return np.array([GAMMA_BOOM, GAMMA_HIGH, GAMMA_LOW])
    if mode == "stick":
        return np.array([GAMMA_BOOM, GAMMA_LOW, GAMMA_HIGH])
    if mode != "combined":
        raise ValueError(f"unknown digging mode {mode!r}; choose from {MODES}")

    solve = lambda g: solve_ik(arm, path, g, lam, dt).qdd  # noqa: E731

    def imbalance(log_ratio):
        qdd = np.asarray(solve(jnp.asarray(_combined_gamma(log_ratio))))
        peak = np.abs(qdd).max(axis=0)
        return np.log(peak[1] / peak[2])  # stick over bucket

    lo, hi = -4.0, 4.0
    if np.sign(imbalance(lo)) == np.sign(imbalance(hi)):
        raise ValueError("combined mode: no gamma3/gamma4 in [1e-4, 1e4] equalises the peaks")
    # Brent's method (scipy) needs far fewer IK runs than bisection for the same accuracy.
    return _combined_gamma(scipy.optimize.brentq(imbalance, lo, hi, xtol=1e-6))


def _combined_gamma(log_ratio):
    """Gamma with log10(gamma3/gamma4) = log_ratio at a fixed geometric mean of 10."""
    return np.array([GAMMA_BOOM, 10.0 ** (1 + log_ratio / 2), 10.0 ** (1 - log_ratio / 2)])


def path_frame(ref_tip, tip_vel, soil: Soil):
    """(unit normals (S, 2), in-cut mask (S,)) of the planned tip path: the normal of the
    planned tip velocity where the plan moves faster than 1 cm/s (0 elsewhere: no direction
    to be normal to), and whether the planned cut depth exceeds 1 mm."""
    speed = np.linalg.norm(tip_vel, axis=-1, keepdims=True)
    normal = np.where(speed > 0.01, np.stack([-tip_vel[:, 1], tip_vel[:, 0]], -1) / np.maximum(speed, 1e-12), 0.0)
    depth = jax.vmap(soil_mod.cut_depth, (None, 0))(soil, jnp.asarray(ref_tip))
    return normal, np.asarray(depth) > 1e-3


def free_space_mask(ref_tip, cfg: Config):
    """(n_steps,) 1.0 in the periods after the first second (the observer's initial error
    has died out: its slow mode decays as 0.975^1000 at the defaults) and before the
    plan's tip first comes within 5 cm of the ground: there the commanded-minus-realised
    acceleration is only the friction compensated at the estimated rate, so the inner
    observer's error is driven by the angle noise almost alone."""
    n, ns = cfg.n_steps, cfg.n_sub
    z = ref_tip[: n * ns, 1].reshape(n, ns)
    above = np.cumprod(np.all(z > cfg.ground_z + 0.05, axis=1)).astype(bool)
    return (above & (np.arange(n) * cfg.ts >= 1.0)).astype(float)
