"""One place for every setting of a run: the paper's values and the documented defaults.

``Config`` is a plain frozen dataclass of Python numbers and strings (hashable, so it
can be read from TOML and compared); ``build.build_model`` turns it into the traced
pytrees. Static choices (controller, structure, step counts) change the program and
recompile; the numbers become array leaves.
"""
from __future__ import annotations

import dataclasses
import enum
import math


class Controller(enum.Enum):
    """The controller variant, as the traced loop sees it (``LoopSpec.controller``)."""
    PAPER = "paper"  # computed torque + the min-max delta_a (17) on the information sets
    CTC = "ctc"  # computed torque on the same sets, no delta_a
    PD = "pd"  # the baseline: PD on the measurement, no sets


class PayloadEstimate(enum.Enum):
    """What payload the computed torque assumes (``LoopSpec.payload_estimate``)."""
    PLAN = "plan"  # integrated along the desired path
    ESTIMATED = "estimated"  # swept along the inner observer's estimated path (two-rate)


class SoilFeedforward(enum.Enum):
    """Where the computed torque's soil-force estimate takes its direction (``LoopSpec.soil_ff``)."""
    ESTIMATED = "estimated"  # the paper's CTC: the estimated tip velocity (a relay inside the loop)
    PLAN = "plan"  # the planned joint rates at the estimated pose: no feedback through the direction


class PayloadModel(enum.Enum):
    """How soil enters the bucket (``exjax.soil.payload_rates``, ``LoopSpec.payload_model``)."""
    FRONT = "front"  # only what the teeth cut fresh, past the cut front (A55)
    SPEED = "speed"  # rho b h |v_tip| in any direction (MODEL.md; before session 13)


class SoilContact(enum.Enum):
    """How the plant's cutting force turns with the teeth's motion (``exjax.soil``, A58)."""
    ELASTIC = "elastic"  # a Dahl contact: the force builds up over contact_length of travel, held at rest
    FADE = "fade"  # the quasi-static force, its direction the velocity's, fading below speed_eps (before session 14)


class Integrator(enum.Enum):
    """The plant's integrator over one substep (``exjax.plant.INTEGRATORS``)."""
    RK4 = "rk4"
    HEUN = "heun"  # RK2, explicit trapezoid
    MIDPOINT = "midpoint"  # RK2, explicit midpoint
    RALSTON3 = "ralston3"  # Ralston's RK3: three derivatives, every stage weight >= 0 (A61 holds)
    SYMPLECTIC_EULER = "symplectic_euler"


CONTROLLERS = tuple(c.value for c in Controller)
INTEGRATORS = tuple(i.value for i in Integrator)
MODES = ("bucket", "stick", "combined")  # digging modes of the dig path (exjax.trajectory)

EXCAVATOR_TORQUE_LIMITS = (6.0e5, 4.15e5, 2.0e5)
"""Reference joint-torque limits [N m] (boom, stick, bucket) of a 20-25 t excavator,
docs/assumptions.md A49: the boom from two 120 mm cylinders at 35 MPa (Cat 320 sheet) on an
assumed 0.76 m lever; the stick and bucket from a 24 t machine's breakout forces (106 and
149 kN, Doosan DX235LCR) at our stick + bucket (3.92 m) and bucket (1.33 m) radii."""

STRUCTURES = ("single", "two_rate")
ETA_METHODS = ("corner", "envelope", "derived", "structured")


@dataclasses.dataclass(frozen=True)
class Config:
    # loop structure (static)
    controller: str = "paper"  # paper | ctc | pd
    structure: str = "single"  # single: everything at Ts; two_rate: CTC at the substep rate
    ts: float = 0.1  # control period [s], paper section 5
    n_sub: int = 10  # plant substeps per period (10 ms)
    integrator: str = "rk4"  # the plant's integrator over a substep (Integrator)
    plant_steps: int = 1  # integrator steps per substep, torque held (> 1: a fine-step reference)
    n_dirs: int = 32  # template directions of the information sets
    rate_strip: bool = False  # two-rate: cut each prediction by the e_dot interval of the period's 1 ms samples (A61)
    sample_slabs: bool = False  # with rate_strip: and by a slab in (e, e_dot) per chosen sample (A62)
    soil_shift: bool = False  # with rate_strip: the period's Omega_eta takes the soil estimate as a known shift (A71)
    # kinematic control
    mode: str = "combined"
    ik_lambda: float = 1e-2
    # gains and cost (per joint)
    kp: tuple = (1.0, 1.0, 1.0)
    kv: tuple = (1.2, 1.2, 1.2)
    p11: tuple = (3.2, 3.2, 3.2)
    p12: tuple = (1.12, 1.12, 1.12)
    p22: tuple = (1.86, 1.86, 1.86)
    r: tuple = (0.7, 0.5, 0.2)
    da_limit: float = math.inf  # |delta_a| limit [rad/s^2] (Omega_u of (17)), off by default
    torque_limit: tuple = (math.inf, math.inf, math.inf)  # [N m], off by default
    torque_excess_bound: tuple = (0.0, 0.0, 0.0)  # [N m] stated bound on the command's excess over
    # the limit; the structured Omega_eta includes |D^-1| times it (A49), checked at every substep
    pd_wn: float = 2.0  # PD: natural frequency [rad/s] scaled by D(q0) into torque gains
    observer_alpha: float = 0.05  # two-rate inner alpha-beta observer
    observer_beta: float = 0.002
    observer_vel_bound: float = 0.05  # assumed bound on its velocity error [rad/s] (corner, envelope)
    comp_speed_eps: float = 0.01  # speed below which the controller's soil estimate fades [m/s]
    payload_estimate: str = "plan"  # plan: along the desired path; estimated: the inner observer's path (two-rate only)
    soil_ff: str = "estimated"  # the CTC's soil-force direction: the estimated tip velocity (paper) or the plan's (A48)
    # arm and soil
    com_fraction: float = 0.5
    inertia_about: str = "com"
    friction_scale: float = 1.0
    width: float = 1.0
    psi: float = 0.25
    bucket_volume: float = 1.0  # capacity [m^3] (A55); 0: none
    payload_model: str = "front"  # front | speed: how soil enters the bucket (A55)
    soil_contact: str = "fade"  # fade | elastic: how the plant's cutting force follows the teeth (A58;
    # elastic needs a plant step <= 1 ms: the two-rate family's)
    contact_length: float = 0.01  # elastic: travel over which the force builds up to k_c b h [m] (A58)
    contact_length_spread: float = 1.0  # elastic: each sample's contact length drawn log-uniform in
    # [contact_length / spread, contact_length * spread] (A59; 1: every sample at contact_length)
    speed_eps: float = 0.01  # fade: tip speed over which the plant's cutting force fades in [m/s]
    ground_z: float = -1.8
    kc_range: tuple = (117600.0, 245000.0)
    rho_range: tuple = (1600.0, 1900.0)
    noise_deg: float = 0.5
    # initial state: |e0| and |e_dot0| bounds (the initial information set)
    init_e_deg: float = 0.5
    init_edot_deg: float = 0.5
    # Omega_eta method (docs/estimator.md)
    eta_margin: float = 0.5  # relative inflation of the corner evaluation
    eta_floor: float = 0.05  # absolute inflation [rad/s^2]
    eta_window: int = 5  # +- periods over which the corner evaluation is maximised
    eta_method: str = "corner"  # corner | envelope | derived | structured (docs/estimator.md)
    eta_depth_margin: float = 0.05  # envelope: cut depth allowed beyond the planned one [m]
    payload_factor: float = 1.0  # derived: |D^-1| bounded over payloads up to this x the plan's
    payload_error: float = 0.0  # derived: assumed bound on |true - estimated payload| [kg]
    payload_speed_bound: float = 0.0  # > 0: |payload error| also <= rho_max b this int h_env dt per period [m/s] (A54)
    payload_error_affine: tuple = ()  # (c, d): the payload error also <= c x the true payload + d [kg] (A68); (): none
    accel_bound: tuple = (math.inf, math.inf, math.inf)  # derived: assumed bound on |a| [rad/s^2]
    observer_angle_bound_deg: tuple = (1.5, 1.5, 6.0)  # structured: stated bound on the inner observer's |th - q| [deg]
    observer_rate_bound_deg: tuple = (60.0, 100.0, 360.0)  # structured: the same for |thd - qd| [deg/s]
    # what the Monte-Carlo samples (may break the controller's assumptions on purpose)
    sample_range_scale: float = 1.0  # true k_c, rho_s ranges widened about their middle by this factor
    mass_mismatch: float = 0.0  # true link masses drawn in (1 +- mass_mismatch) x nominal
    noise_sample_scale: float = 1.0  # true angle noise drawn in +- this x noise_deg
    init_error_sample_scale: float = 1.0  # true initial error drawn in +- this x the initial set
    # (0: the paper's Fig. 6, which starts at zero error; the estimator still assumes the set)
    # soil profile knots along x [m]
    knots_x: tuple = (3.5, 4.25, 5.0, 5.75, 6.5, 7.25)

    def validate(self):
        """Raise ValueError with a one-line reason for any inconsistent setting."""
        def finite_pos(name, v):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite positive number, got {v!r}")

        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose from {', '.join(CONTROLLERS)}")
        if self.structure not in STRUCTURES:
            raise ValueError(f"unknown structure {self.structure!r}; choose from {', '.join(STRUCTURES)}")
        if self.mode not in MODES:
            raise ValueError(f"unknown digging mode {self.mode!r}; choose from {', '.join(MODES)}")
        for name in ("ts", "ik_lambda", "width", "noise_deg", "com_fraction", "pd_wn", "comp_speed_eps", "speed_eps",
                     "contact_length", "sample_range_scale", "noise_sample_scale"):
            finite_pos(name, getattr(self, name))
        for name in ("n_sub", "plant_steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; choose from {', '.join(INTEGRATORS)}")
        for name in ("kc_range", "rho_range"):
            pair = getattr(self, name)
            if len(pair) != 2 or not (math.isfinite(pair[0]) and math.isfinite(pair[1]) and 0 < pair[0] < pair[1]):
                raise ValueError(f"{name} must be an increasing pair of positive numbers, got {pair!r}")
        for name in ("kp", "kv", "p11", "p22", "r"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(math.isfinite(v) and v > 0 for v in vals):
                raise ValueError(f"{name} must be three finite positive numbers, got {vals!r}")
        for a, b, c in zip(self.p11, self.p12, self.p22):
            if not (math.isfinite(b) and a * c - b * b > 0):
                raise ValueError("each P block [[p11, p12], [p12, p22]] must be positive definite")
        if not (0 <= self.psi < 10 and math.isfinite(self.psi)):
            raise ValueError(f"psi must be in [0, 10), got {self.psi!r}")
        if self.init_e_deg < 0 or self.init_edot_deg < 0 or self.eta_margin < 0:
            raise ValueError("initial-set widths and eta margins must be >= 0")
        if not (math.isfinite(self.eta_floor) and self.eta_floor > 0):
            raise ValueError("eta_floor must be a finite positive number (Omega_eta must contain 0 strictly)")
        if not 0 <= self.init_error_sample_scale <= 1:  # above 1: outside the initial set, unchecked
            raise ValueError("init_error_sample_scale must be in [0, 1] (the initial set's fraction)")
        if not (math.isfinite(self.mass_mismatch) and 0 <= self.mass_mismatch < 1):
            raise ValueError("mass_mismatch must be in [0, 1)")
        if self.eta_method not in ETA_METHODS:
            raise ValueError(f"unknown eta_method {self.eta_method!r}; choose from {', '.join(ETA_METHODS)}")
        lim, exc = self.torque_limit, self.torque_excess_bound
        if len(lim) != 3 or not all(v > 0 for v in lim) or len(exc) != 3 or not all(0 <= v < math.inf for v in exc):
            raise ValueError("torque_limit must be three numbers > 0 (inf: off) and torque_excess_bound three "
                             "finite numbers >= 0")
        if any(v > 0 for v in exc) and (self.eta_method != "structured" or not all(math.isfinite(v) for v in lim)):
            raise ValueError("torque_excess_bound > 0 needs finite torque limits and the structured Omega_eta (A49)")
        for name, kind in (("payload_estimate", PayloadEstimate), ("payload_model", PayloadModel),
                           ("soil_contact", SoilContact), ("soil_ff", SoilFeedforward)):
            if getattr(self, name) not in (choices := tuple(m.value for m in kind)):
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; choose from {', '.join(choices)}")
        spread = self.contact_length_spread
        if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread >= 1):
            raise ValueError(f"contact_length_spread must be a finite number >= 1, got {spread!r}")
        if spread > 1 and self.soil_contact != "elastic":
            raise ValueError("contact_length_spread > 1 needs soil_contact = 'elastic' (the fade has no contact "
                             "length)")
        if not self.contact_length / spread >= 0.005 * (1 - 1e-12):
            raise ValueError(f"contact_length / contact_length_spread must be >= 0.005 m (the shortest measured to "
                             f"converge at a 1 ms step, A58), got {self.contact_length / spread!r}")
        if self.soil_contact == "elastic" and self.ts / self.n_sub / self.plant_steps > 1e-3 * (1 + 1e-9):
            raise ValueError(f"soil_contact = 'elastic' needs a plant step <= 1 ms (its spring and relaxation, A58); "
                             f"this one is {1e3 * self.ts / self.n_sub / self.plant_steps:g} ms: raise n_sub or "
                             "plant_steps")
        if self.payload_estimate == "estimated" and self.structure != "two_rate":
            raise ValueError("payload_estimate = 'estimated' needs structure = 'two_rate'")
        if self.eta_method in ("derived", "structured") and self.structure != "two_rate":
            raise ValueError(f"eta_method = {self.eta_method!r} needs structure = 'two_rate'")
        for name in ("observer_angle_bound_deg", "observer_rate_bound_deg"):
            vals = getattr(self, name)
            if len(vals) != 3 or not all(math.isfinite(v) and v > 0 for v in vals):
                raise ValueError(f"{name} must be three finite positive numbers, got {vals!r}")
        if not (0 < self.observer_alpha < 2 and 0 < self.observer_beta < 4 - 2 * self.observer_alpha):
            raise ValueError("the inner observer needs 0 < observer_alpha < 2 and 0 < observer_beta < 4 - 2 alpha "
                             "(stability of the alpha-beta filter)")
        for name in ("payload_error", "payload_speed_bound", "eta_depth_margin", "friction_scale", "bucket_volume"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be finite and >= 0")
        aff = self.payload_error_affine
        if aff and not (len(aff) == 2 and all(math.isfinite(v) and v >= 0 for v in aff) and aff[1] > 0
                        and self.eta_method in ("derived", "structured")):
            raise ValueError(f"payload_error_affine must be empty or (c >= 0, d > 0) finite, with eta_method = "
                             f"'derived' "
                             f"or 'structured' (it is their premise), got {aff!r}")
        if len(self.accel_bound) != 3 or not all(v > 0 for v in self.accel_bound):
            raise ValueError("accel_bound must be three positive numbers")
        if self.eta_method in ("derived", "structured") and self.payload_error > 0 \
                and not all(math.isfinite(v) for v in self.accel_bound):
            raise ValueError("eta_method = 'derived' with a payload_error needs a finite accel_bound")
        if not (math.isfinite(self.payload_factor) and self.payload_factor >= 1):
            raise ValueError("payload_factor must be finite and >= 1")
        if self.rate_strip and (self.structure != "two_rate" or self.integrator == "symplectic_euler"
                                or self.eta_method not in ("derived", "structured")):
            raise ValueError("rate_strip needs two_rate, the derived or structured Omega_eta (|a - qdd| <= M "
                             "checked) and an integrator other than symplectic_euler (A61; pd has no sets to cut)")
        if self.sample_slabs and not self.rate_strip:
            raise ValueError("sample_slabs needs rate_strip (A62 rests on A61's premise)")
        if self.soil_shift and not (self.rate_strip and self.eta_method == "structured"):
            raise ValueError("soil_shift needs rate_strip and the structured Omega_eta (A71 narrows the period's bound "
                             "of A60 and A63; pd, which has no sets, ignores it)")
        k = list(self.knots_x)
        if len(k) < 2 or any(b <= a for a, b in zip(k, k[1:])):
            raise ValueError("knots_x must be at least two increasing positions")
        return self

    @property
    def n_steps(self) -> int:
        return int(round(10.0 / self.ts))


TWO_RATE = dict(structure="two_rate", n_sub=100, kp=(900.0,) * 3, kv=(60.0,) * 3, eta_method="structured",
                eta_margin=0.1, eta_depth_margin=0.3, payload_estimate="estimated", payload_error=1200.0,
                payload_error_affine=(), payload_speed_bound=1.0, payload_factor=6.0, accel_bound=(60.0, 72.0, 300.0),
                observer_angle_bound_deg=(1.5, 1.5, 6.0), observer_rate_bound_deg=(60.0, 100.0, 360.0),
                soil_contact="elastic",
                contact_length_spread=2.0, rate_strip=True, soil_shift=True)
"""The two-rate structure (MODEL.md "Rates"; docs/assumptions.md A13, A25-A28, A39-A41 and the
raises A52-A67; A68 withdrawn, A69): CTC on its own 1 ms angle samples with a 30 rad/s critically damped loop, the
payload estimated along the observer's path, and the structured Omega_eta (docs/estimator.md):
the soil torque's mismatch in any direction at the envelope's depth (plan + 30 cm, A64), the
payload error (at most 1200 kg, A56, and the bucket's capacity, A55; A68's 0.9 x the true
payload + 100 kg was broken by a search, A69) under |a| <= accel_bound (A65, A66), the rigid-body
and friction terms at the stated observer error (A65), margin 0.1,
plus the observer's part; every premise checked at every 1 ms substep. The estimator's sets cut by
the period's 1 ms samples (A61, A63), the payload its model took (A70) and, since session 37, its own
soil estimate as a known shift (A71). The plant: RK4 at 1 ms
(A21, A47) with the elastic soil contact (A58), its contact length drawn per sample in [0.5,
2] cm (A59)."""

TWO_RATE_DERIVED = dict(TWO_RATE, eta_method="derived", eta_margin=0.5, eta_depth_margin=0.05, payload_error=2500.0,
                        payload_factor=2.5, accel_bound=(40.0, 40.0, 150.0), rate_strip=False, soil_shift=False)
"""The session-3 two-rate default (A25-A28): the derived Omega_eta, sound under its checked
premises but 100-300 times the realised |eta| (docs/estimator.md); kept to compare."""

TWO_RATE_CORNER = dict(structure="two_rate", n_sub=100, kp=(900.0,) * 3, kv=(60.0,) * 3, eta_margin=3.0,
                       observer_vel_bound=0.2, soil_contact="elastic", contact_length_spread=2.0)
"""The earlier two-rate defaults (A17): the stated corner method with margin 3 and an assumed
observer velocity-error bound; insufficient (docs/findings.md, docs/estimator.md), kept to show it."""


# Keys added after runs were saved, with the value those runs had: a saved configuration
# without the key, or with it at this value, is the same configuration (resume, merge,
# baselines and hashes compare ``comparable`` dicts).
LATER_KEYS = {"soil_ff": "estimated", "init_error_sample_scale": 1.0, "torque_excess_bound": [0.0, 0.0, 0.0],
              "payload_speed_bound": 0.0, "payload_model": "speed", "bucket_volume": 0.0,
              "soil_contact": "fade", "speed_eps": 0.01, "contact_length": 0.01,
              "contact_length_spread": 1.0, "rate_strip": False,
              "sample_slabs": False, "payload_error_affine": [], "soil_shift": False}


def comparable(d: dict) -> dict:
    """A configuration dict without the later keys at the value older runs had."""
    def plain(v):  # a tuple (a Config's) and a list (JSON's) of the same values are one value
        return list(v) if isinstance(v, tuple) else v

    return {k: v for k, v in d.items() if not (k in LATER_KEYS and plain(v) == plain(LATER_KEYS[k]))}


def same_as_saved(saved: dict | None, cfg: "Config") -> bool:
    """Whether a configuration saved in a summary.json (JSON types) is ``cfg``."""
    import json

    return comparable(saved or {}) == comparable(json.loads(json.dumps(dataclasses.asdict(cfg))))


def two_rate_config(**changes) -> Config:
    """Config of the two-rate structure with its documented defaults (TWO_RATE)."""
    return dataclasses.replace(Config(**TWO_RATE), **changes).validate()


def from_dict(d: dict) -> Config:
    """Config from a flat mapping (e.g. a TOML table); unknown keys are an error."""
    fields = {f.name: f for f in dataclasses.fields(Config)}
    out = {}
    for key, val in d.items():
        if key not in fields:
            raise ValueError(f"unknown config key {key!r}")
        default = fields[key].default
        if isinstance(default, tuple):
            if not isinstance(val, (list, tuple)) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in val):
                raise ValueError(f"config key {key!r} must be a list of numbers")
            val = tuple(float(v) for v in val)
        elif isinstance(default, bool) or isinstance(default, str):
            if not isinstance(val, type(default)):
                raise ValueError(f"config key {key!r} must be a {type(default).__name__}")
        elif isinstance(default, int) and not isinstance(default, bool):
            if not isinstance(val, int):
                raise ValueError(f"config key {key!r} must be an integer")
        elif isinstance(default, float):
            if not isinstance(val, (int, float)) or isinstance(val, bool):
                raise ValueError(f"config key {key!r} must be a number")
            val = float(val)
        out[key] = val
    return Config(**out).validate()
