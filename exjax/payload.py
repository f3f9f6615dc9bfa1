"""The payload error's part of Omega_eta (docs/estimator.md): the bucket's capacity and the
|D^-1| grid's payloads, the payload-error premise per period (A54, A56) and the affine one
in the true payload (A68), and what a payload error within them does to a - qdd (A57).
``exjax.disturbance`` adds it to the other parts."""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from exjax import dynamics as dyn
from exjax.config import Config
from exjax.corners import window_max
from exjax.params import Arm

N_MASS = 17  # true payloads from 0 to the cap the payload part is taken at (16 cells of at most 119 kg)


def bucket_cap(cfg: Config) -> float:
    """The heaviest payload the bucket holds [kg]: rho_max x bucket_volume (A55; inf without
    a capacity). The plant's payload and the estimate both stop there, so neither, nor their
    difference, can exceed it while rho_s stays in its range (the loop checks the payload)."""
    return cfg.rho_range[1] * cfg.bucket_volume * (1 + 1e-9) if cfg.bucket_volume > 0 else math.inf


def payload_grid(m_nom, cfg: Config):
    """(5,) the payloads the |D^-1| bounds are maximised over: 0 to the smaller of
    payload_factor x the plan's heaviest at rho's maximum and the bucket's capacity (the cap
    the loop checks)."""
    top = jnp.max(m_nom) * cfg.rho_range[1] / (0.5 * sum(cfg.rho_range)) * cfg.payload_factor
    return jnp.linspace(0.0, 1.0, 5) * jnp.minimum(top, bucket_cap(cfg))


def payload_error_bound(depth_bound, width, cfg: Config):
    """(n_steps,) the payload-error premise per period [kg] (A54): payload_error, and with
    payload_speed_bound V > 0 at most rho_max b V Ts (h_0 + ... + h_k), h the envelope's
    depth per period: what tip speeds up to V at depths inside the envelope can sweep into
    the bucket, or into the estimate, by the end of period k; and at most the bucket's
    capacity (``bucket_cap``: both payloads lie in [0, cap]). The loop checks the payload
    error itself against it at every substep, so the premise can fail whatever V is."""
    pe = np.full(cfg.n_steps, min(float(cfg.payload_error), bucket_cap(cfg)))
    if cfg.payload_speed_bound > 0:
        swept = cfg.rho_range[1] * float(width) * cfg.payload_speed_bound * cfg.ts * np.cumsum(np.asarray(depth_bound))
        pe = np.minimum(pe, swept)
    return pe


def affine_premise(cfg: Config):
    """(c, d) of the payload-error premise |dm| <= c m + d, m the true payload (A68); (0, inf)
    where none is stated, so that c m + d is inf."""
    return tuple(float(v) for v in cfg.payload_error_affine) if cfg.payload_error_affine else (0.0, math.inf)


def payload_cell_premise(pe, masses, cfg: Config):
    """(cells, n_steps) the payload-error premise over each cell [m_j, m_j+1] of the true
    payloads ``masses``: min(pe_k, c m_j+1 + d), the largest |dm| the period's premise (A54)
    and the affine one (A68) allow anywhere in the cell. Without an affine premise, pe_k."""
    c, d = affine_premise(cfg)
    top = c * np.asarray(masses, float)[1:] + d  # (cells,) the affine premise at each cell's heavier end
    return np.minimum(np.asarray(pe, float)[None, :], top[:, None])


def cell_max(g, masses, pe, cfg: Config):
    """max over the cells of payload_cell_premise x the larger of g at the cell's two ends;
    g (n_mass, n_steps, ...) per true payload (period and window maxima taken). Where the
    premise is the same in every cell this is pe_k x max over the masses of g."""
    prem = payload_cell_premise(pe, masses, cfg)  # (cells, n)
    ends = np.maximum(g[:-1], g[1:])
    return np.max(prem.reshape(prem.shape + (1,) * (g.ndim - 2)) * ends, axis=0)


def payload_mismatch_bound(arm: Arm, q, qd, m_nom, pe, cfg: Config, structured: bool = False, n_mass: int = N_MASS):
    """(n_steps, 3) what a payload error does to a - qdd, along the plan.

    With the estimate m^ and the true payload m = m^ + dm, D(m) = D(m^) + dm P and
    N(m) = N(m^) + dm n_1 (P, n_1 the payload's inertia and bias per kg at the bucket COM):
    a - qdd = dm D(m)^-1 (P a + n_1), D at the TRUE payload. For a given true payload it is
    linear in dm, so over |dm| <= pe_k (the period's premise, ``payload_error_bound``) and
    |a| <= accel_bound it is at most pe_k g(m), g(m) = |D(m)^-1 P| accel_bound + |D(m)^-1 n_1|
    (``structured``: the exact maximum of the linear map over the |a| box, per joint; else
    |D(m)^-1| (|P| accel_bound + |n_1|)). g is taken on the true payloads m in [0, the |D^-1|
    grid's cap] (n_mass points; the cap is checked) at every pose of the period and
    +- eta_window periods; with the affine premise |dm| <= c m + d (A68) the premise differs
    from cell to cell of that grid, and each cell takes its largest (``cell_max``). Inflated
    by 10 % for the grids. Until session 13 the grid paired dm with the plan's payload as the
    estimate, which misses an estimate heavier than the plan over a light true payload.
    Without a swept-soil premise (payload_speed_bound = 0) it is zero while the plan has no
    payload within the window, as before."""
    n, ns = cfg.n_steps, cfg.n_sub
    masses = np.linspace(0.0, float(payload_grid(np.asarray(m_nom), cfg)[-1]), n_mass)
    g = np.asarray(_payload_gain(arm, q[: n * ns], qd[: n * ns], jnp.asarray(masses), jnp.asarray(cfg.accel_bound),
                                 structured))  # (n_mass, S, 3)
    g = np.stack([window_max(gi.reshape(n, ns, 3).max(axis=1), cfg.eta_window) for gi in g])
    v = 1.1 * cell_max(g, masses, pe, cfg)
    if cfg.payload_speed_bound > 0:
        return v
    has = window_max(np.asarray(m_nom)[: n * ns].reshape(n, ns).max(axis=1) > 1.0, cfg.eta_window)  # softplus > 0
    return np.where(has[:, None], v, 0.0)


@functools.partial(jax.jit, static_argnums=5)
def _payload_gain(arm: Arm, q, qd, masses, a_max, structured: bool):
    """(n_mass, S, 3) at every pose of the plan, the payload error's effect per kg, at each of
    the true payloads ``masses``."""
    def at(qi, qdi):
        p = dyn.mass_matrix(arm, qi, 1.0) - dyn.mass_matrix(arm, qi, 0.0)
        b = dyn.bias_forces(arm, qi, qdi, 1.0) - dyn.bias_forces(arm, qi, qdi, 0.0)
        v = jnp.abs(p) @ a_max + jnp.abs(b)

        def one(m):
            d_inv = jnp.linalg.inv(dyn.mass_matrix(arm, qi, m))
            if structured:
                return jnp.abs(d_inv @ p) @ a_max + jnp.abs(d_inv @ b)
            return jnp.abs(d_inv) @ v

        return jax.vmap(one)(masses)

    return jnp.moveaxis(jax.vmap(at)(q, qd), 1, 0)
