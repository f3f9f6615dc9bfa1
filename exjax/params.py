"""Static model parameters of the excavator arm and the soil, as immutable pytrees.

Every number that the paper leaves out is a default here, named once, and listed in
``docs/assumptions.md``. Everything that can be sampled or tuned is an array leaf, so
it can be ``vmap``-ped or differentiated; nothing here changes array shapes.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = Any

G_EARTH = 9.81  # [m/s^2], MODEL.md conventions


def pytree_dataclass(cls):
    """Frozen dataclass registered as a pytree (fields with metadata static=True are static)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def replace(obj, **changes):
    """Functional update of a pytree dataclass (like ``brax.State.replace``)."""
    return dataclasses.replace(obj, **changes)


@pytree_dataclass
class Arm:
    """Rigid 3-link planar arm: boom, stick, bucket (paper Table 1, Koivo et al. 1996).

    Attributes:
        length: (3,) link lengths [m].
        mass: (3,) link masses [kg].
        inertia: (3,) link inertia about its centre of mass [kg m^2].
        com_dist: (3,) distance joint -> centre of mass [m].
        com_angle: (3,) angle of the centre of mass off the link line [rad].
        viscous: (3,) viscous friction [N m s/rad].
        coulomb: (3,) Coulomb friction level [N m].
        coulomb_speed: () speed scale of the smooth Coulomb term tanh(qd/s) [rad/s].
        gravity: () gravitational acceleration [m/s^2].
    """

    length: Array
    mass: Array
    inertia: Array
    com_dist: Array
    com_angle: Array
    viscous: Array
    coulomb: Array
    coulomb_speed: Array
    gravity: Array


# Friction defaults (assumption, docs/assumptions.md A4): hydraulic arms are heavily
# damped; these give a boom/stick/bucket mechanical time constant I_joint/b of a few s.
DEFAULT_VISCOUS = (1.0e4, 1.5e3, 2.0e2)
DEFAULT_COULOMB = (2.0e3, 4.0e2, 1.0e2)


def default_arm(
    com_fraction: float = 0.5,
    inertia_about: str = "com",
    viscous=DEFAULT_VISCOUS,
    coulomb=DEFAULT_COULOMB,
    coulomb_speed: float = 0.02,
) -> Arm:
    """Table 1 arm with MODEL.md defaults (COM at mid-link, inertia about the COM).

    Args:
        com_fraction: centre of mass distance as a fraction of the link length.
        inertia_about: "com" (Table 1 inertia taken about the centre of mass, default)
            or "joint" (taken about the proximal joint; converted to the COM here by the
            parallel-axis theorem).
        viscous, coulomb: (3,) friction coefficients; pass zeros for a frictionless arm.
        coulomb_speed: smoothing speed of the Coulomb term [rad/s].
    """
    # arithmetic in NumPy: eager jnp operations would each compile on a cold start
    length = np.array([5.16, 2.59, 1.33])
    mass = np.array([1566.0, 735.0, 432.0])
    inertia = np.array([14250.6, 727.7, 224.6])
    com_dist = com_fraction * length
    if inertia_about == "joint":
        inertia = inertia - mass * com_dist**2
        if np.any(inertia <= 0):
            raise ValueError("inertia about the joint is smaller than m d^2: inconsistent")
    elif inertia_about != "com":
        raise ValueError(f"inertia_about must be 'com' or 'joint', got {inertia_about!r}")
    f = lambda a: jnp.asarray(np.asarray(a, dtype=float))  # noqa: E731
    return Arm(length=f(length), mass=f(mass), inertia=f(inertia), com_dist=f(com_dist), com_angle=f(np.zeros(3)),
               viscous=f(viscous), coulomb=f(coulomb), coulomb_speed=f(coulomb_speed), gravity=f(G_EARTH))


@pytree_dataclass
class Soil:
    """Dombrovskij cutting model (paper (3)-(4)) and the ground.

    Attributes:
        ground_z: () height of the flat ground surface in the boom-foot frame [m].
        width: () bucket width b [m].
        psi: () ratio F_n / F_t, paper (4).
        depth_smoothing: () softplus width of the cut depth h [m].
        speed_eps: () speed below which the cutting force fades out smoothly [m/s].
        kc_range: (2,) specific cutting force range [N/m^2] (loam, paper section 5).
        rho_range: (2,) soil density range [kg/m^3].
        bucket_volume: () the bucket's capacity [m^3] (inf: none, docs/assumptions.md A55).
        contact_length: () tool travel over which the elastic contact's force builds up to
            k_c b h [m] (``SoilContact.ELASTIC``, docs/assumptions.md A58).
    """

    ground_z: Array
    width: Array
    psi: Array
    depth_smoothing: Array
    speed_eps: Array
    kc_range: Array
    rho_range: Array
    bucket_volume: Array
    contact_length: Array


def default_soil(width: float = 1.0, psi: float = 0.25, bucket_volume: float = 1.0,
                 contact_length: float = 0.01) -> Soil:
    """Loam of the paper's section 5 with the MODEL.md defaults (flat ground at -1.8 m)."""
    return Soil(
        ground_z=jnp.asarray(-1.8),
        width=jnp.asarray(width),
        psi=jnp.asarray(psi),
        depth_smoothing=jnp.asarray(0.005),
        speed_eps=jnp.asarray(0.01),
        kc_range=jnp.array([117600.0, 245000.0]),
        rho_range=jnp.array([1600.0, 1900.0]),
        bucket_volume=jnp.asarray(bucket_volume if bucket_volume > 0 else np.inf),
        contact_length=jnp.asarray(contact_length),
    )


def nominal_soil_values(soil: Soil):
    """Mid-range (k_c, rho_s): what the controller assumes (MODEL.md "Control")."""
    return jnp.mean(soil.kc_range), jnp.mean(soil.rho_range)
