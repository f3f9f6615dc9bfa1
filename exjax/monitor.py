"""Soundness flags of one control step, computed from the true state apart from the
estimator (which never sees it): is the true state in the set the estimator keeps, and
did the true disturbance stay inside the bound the sets were built with, and the payload
error inside its premise?"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from exjax import rfunctions as rf
from exjax import sets


def containment(tmpl: sets.Template, h_pred, x_true, lo, hi, noise, tol):
    """(contained (3,), margin (3,)): the true (e, e_dot) in Omega_r = prediction cut by the
    strip, by the R-function of the two; margin is that R-function over the strip's
    half-width (below 0 the set lost the true state)."""
    phi_r = rf.r_and(jax.vmap(sets.rfunction, (None, 0, 0))(tmpl, h_pred, x_true),
                     sets.strip_rfunction(x_true, lo, hi))
    return phi_r >= -tol, phi_r / noise


def disturbance_in(tmpl: sets.Template, w_support, w_true, tol):
    """(3,) the realised disturbance w_k of the design model inside B_d Omega_eta."""
    return jax.vmap(sets.rfunction, (None, 0, 0))(tmpl, w_support, w_true) >= -tol


def eta_in(eta_sub, lo, hi, tol=1e-12):
    """(3,) every substep's eta inside Omega_eta = [lo, hi] (per joint)."""
    return jnp.all((eta_sub >= lo - tol) & (eta_sub <= hi + tol), axis=0)


def payload_premise(b, k, m_true, m_use):
    """(3,): |dm| [kg] and, twice, |dm| over its premise min(pe_k, c m + d) at the true
    payload m (A54, A68; above 1: broken). Without the affine premise, |dm| / pe_k."""
    err = jnp.abs(m_true - m_use)
    c, d = b.payload_error_affine[0], b.payload_error_affine[1]
    ratio = err / jnp.minimum(b.payload_error[k], c * m_true + d)
    return jnp.stack([err, ratio, ratio])
