"""sin and cos in one vectorisable evaluation, for the loop's kinematics.

XLA's CPU backend evaluates ``jnp.sin`` and ``jnp.cos`` in float64 by a scalar call to the C
library per element (about 14 ns each here, against 3 ns for ``jnp.exp``, which it
vectorises); the two-rate loop evaluated 72 of them per sample and substep. Replacing them made
the default command 1.28x faster (median of two alternating runs each,
docs/results/sincos_ab_s16.json). ``sincos`` is the classical
Cody-Waite reduction by pi/2 in three parts and Cephes' minimax polynomials on
[-pi/4, pi/4] (the coefficients of Moshier's ``sin.c``), written as array arithmetic that
XLA fuses and vectorises: both values for about 3 ns per element. Accuracy (tested):
within 2.3e-16 absolute of NumPy's sin and cos for |x| <= 1000; the arm's angles stay
within a few radians. No library offers this for XLA's CPU backend (``jax.numpy`` lowers to
the same scalar calls), hence this module. The derivative is exact (custom JVP: d sin = cos
dx, d cos = -sin dx, from the same evaluation), so gradients through the loop keep working.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_SIN = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
        -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
        2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)
# pi/2 in three parts whose products with a small integer are exact in float64
_HALF_PI = (2 * 7.85398125648498535156e-1, 2 * 3.77489470793079817668e-8, 2 * 2.69515142907905952645e-15)


def _horner(coef, z):
    p = coef[0]
    for c in coef[1:]:
        p = p * z + c
    return p


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x), elementwise; float64 to about 1 ulp for |x| <= 1000 (float32 inputs
    are computed in their own precision)."""
    x = jnp.asarray(x)
    j = jnp.round(x * (2 / np.pi))  # the quadrant's index: x = j pi/2 + r, |r| <= pi/4
    r = ((x - j * _HALF_PI[0]) - j * _HALF_PI[1]) - j * _HALF_PI[2]
    z = r * r
    s = r + r * z * _horner(_SIN, z)
    c = 1.0 - 0.5 * z + z * z * _horner(_COS, z)
    n = jnp.mod(j, 4.0)  # 0..3: sin x = s, c, -s, -c; cos x = c, -s, -c, s
    sin = jnp.where(n == 0, s, jnp.where(n == 1, c, jnp.where(n == 2, -s, -c)))
    cos = jnp.where(n == 0, c, jnp.where(n == 1, -s, jnp.where(n == 2, -c, s)))
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)
