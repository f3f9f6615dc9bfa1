"""Samplers of the uncertainty (MODEL.md "Soil resistance") and batch reductions.

Each sample is reproducible from the seed and its index alone: its key is
fold_in(key(seed), index), so any chunking of N gives the same samples.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from exjax import simulate as sim
from exjax.config import Config


def _widen(rng, scale):
    lo, hi = rng
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * scale
    return mid - half, mid + half


def sample_ranges(cfg: Config):
    """The box every realisation lies in (the sampler's and the searches' ranges), as
    NumPy (lo, hi) pairs: k_c, rho_s (possibly widened about their middle on purpose),
    the initial error (e, e_dot), the link mass scale and the elastic contact's length; the
    angle noise lies in +- Model.noise_true."""
    e0, v0 = np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)
    c, spread = cfg.contact_length, cfg.contact_length_spread
    return dict(kc=_widen(cfg.kc_range, cfg.sample_range_scale), rho=_widen(cfg.rho_range, cfg.sample_range_scale),
                x0=(-np.array([e0, v0]) * cfg.init_error_sample_scale,
                    np.array([e0, v0]) * cfg.init_error_sample_scale),
                mass_scale=(1.0 - cfg.mass_mismatch, 1.0 + cfg.mass_mismatch),
                contact_length=(c / spread, c * spread))


CONTACT_STREAM = 0xA59
"""The contact length's draw comes from fold_in(sample key, CONTACT_STREAM), apart from the
split that draws everything else, so adding it (A59) left every other draw of a sample as it was."""


def sample_one(model: sim.Model, cfg: Config, seed_key, index, spec: sim.LoopSpec | None = None):
    """One realisation, a function of (seed, index) alone: k_c and rho_s drawn
    independently at each knot along the cut (uniform in their, possibly widened,
    ranges: "varied arbitrarily"), every angle-noise value the loop consumes, the
    initial error uniform in the initial set, optional mass mismatch, and the elastic
    contact's length log-uniform in its range (A59)."""
    key = jax.random.fold_in(seed_key, index)
    k_kc, k_rho, k_noise, k_x0, k_m = jax.random.split(key, 5)
    n = model.knots_x.shape[0]
    r = sample_ranges(cfg)  # the one statement of the ranges, shared with the searches
    kc = jax.random.uniform(k_kc, (n,), minval=r["kc"][0], maxval=r["kc"][1])
    rho = jax.random.uniform(k_rho, (n,), minval=r["rho"][0], maxval=r["rho"][1])
    x0 = jax.random.uniform(k_x0, (3, 2), minval=-1.0, maxval=1.0) * jnp.asarray(r["x0"][1])
    scale = 1.0 + cfg.mass_mismatch * jax.random.uniform(k_m, (3,), minval=-1.0, maxval=1.0)
    noise = sim.noise_from_key(model, spec or sim.spec_of(cfg), k_noise)
    u = jax.random.uniform(jax.random.fold_in(key, CONTACT_STREAM), (), minval=-1.0, maxval=1.0)
    contact = cfg.contact_length * cfg.contact_length_spread**u
    return sim.Sample(kc=kc, rho=rho, noise=noise, x0=x0, mass_scale=scale, contact_length=contact)


# per-step (n, 3), reduced over samples
STEP_KEYS = ("step_eta", "step_edot", "step_edot_halfwidth", "step_eta_halfwidth")


def step_maxima(red):
    """{key: (n, 3)} the per-step maxima over the finite samples of a batch's reductions
    (the tightness ratios compare them); -inf where no sample is finite."""
    ok = np.asarray(red["finite"]).astype(bool)[:, None, None]
    return {k: np.max(np.where(ok, np.asarray(red[k], float), -np.inf), axis=0) for k in STEP_KEYS if k in red}


def step_argmax(red, keys=("step_eta", "step_edot")):
    """{key: (n, 3)} the index in the batch of the finite sample attaining each per-step
    maximum (``step_maxima``), for the keys the constructed noise aims at."""
    ok = np.asarray(red["finite"]).astype(bool)[:, None, None]
    return {k: np.argmax(np.where(ok, np.asarray(red[k], float), -np.inf), axis=0) for k in keys if k in red}


def reduce_rollout(out):
    """Per-sample worst figures (all (...,) or (..., 3)) from a rollout's per-step arrays."""
    finite = jnp.all(out.finite, axis=-1)
    # premise of the guarantee at step k: every earlier disturbance inside its bound
    # and every angle noise sample up to this step inside its bound
    w_all = jnp.all(out.w_in, axis=-1)
    premise = jnp.cumprod(jnp.concatenate([jnp.ones_like(w_all[..., :1]), w_all[..., :-1]], axis=-1), axis=-1) > 0
    premise = premise & (jnp.cumprod(out.noise_in, axis=-1) > 0)
    cost_bad = out.cost > out.cost_bound * (1 + 1e-9) + 1e-15
    e = jnp.abs(out.e)
    e_dot_abs = jnp.abs(out.e_dot)
    ratio = out.cost / out.cost_bound
    return dict(
        finite=finite,
        max_e=jnp.max(e, axis=-2),  # (3,)
        track_bound=jnp.max(out.track_bound, axis=-2),
        max_tip_err=jnp.max(out.tip_err, axis=-1),
        max_cost_ratio=jnp.max(ratio, axis=(-2, -1)),
        cost_violations=jnp.sum(cost_bad, axis=(-2, -1)),
        containment_violations=jnp.sum(~out.contained, axis=(-2, -1)),
        # soundness proper: violations while the assumptions had held (must be zero)
        containment_violations_premise=jnp.sum(~out.contained & premise[..., None], axis=(-2, -1)),
        cost_violations_premise=jnp.sum(cost_bad & (premise & w_all)[..., None], axis=(-2, -1)),
        premise_steps=jnp.sum(premise, axis=-1),
        eta_violations=jnp.sum(~out.w_in, axis=(-2, -1)),
        # the premise of the derived Omega_eta: |a - qdd| inside the stated mismatch bound
        mismatch_violations=jnp.sum(~out.mismatch_in, axis=(-2, -1)),
        max_payload_err=jnp.max(out.payload_err_peak, axis=-1),  # at every substep [kg]
        depth_violations=jnp.sum(~out.depth_in, axis=-1),  # periods deeper than the envelope assumed
        contact_violations=jnp.sum(~out.contact_in, axis=-1),  # periods with the cutting force above k_c b h
        max_depth=jnp.max(out.depth_peak, axis=-1),  # [m]
        max_premise_ratio=jnp.max(out.premise_ratio, axis=-1),  # above 1: a stated premise broke
        max_premise_ratios=jnp.max(out.premise_ratios, axis=-2),  # (7,) each premise's (records.PREMISES)
        payload_cap_violations=jnp.sum(~out.payload_in, axis=-1),
        payload_error_violations=jnp.sum(out.payload_err_ratio > 1, axis=-1),  # periods past the premise (A54)
        max_payload_err_ratio=jnp.max(out.payload_err_ratio, axis=-1),
        max_observer_err=jnp.max(out.eps_peak, axis=-3),  # (2, 3) inner observer's |th - q|, |thd - qd|
        peak_accel=jnp.max(out.accel_peak, axis=-2),
        noise_violations=jnp.sum(~out.noise_in, axis=-1),  # periods with a noise sample beyond its bound
        empty_sets=jnp.sum(out.empty, axis=(-2, -1)),
        peak_tau=jnp.max(out.tau_peak, axis=-2),  # delivered (saturated) torque
        peak_tau_cmd=jnp.max(out.tau_cmd_peak, axis=-2),  # commanded, before saturation
        torque_excess_periods=jnp.sum(~out.torque_in, axis=-2),  # (3,) periods with the command past limit + excess
        final_payload=out.payload[..., -1],
        # the falsification objectives (exjax.falsify), exact, at the plant's rate
        peak_e_sub=jnp.max(out.e_peak, axis=-2),  # (3,) [rad], every 1 ms state
        peak_tip_sub=jnp.max(out.tip_err_peak, axis=-1),  # [m]
        # the paper's metrics (A50), every 1 ms state while the plan's teeth are in the soil
        peak_e_cut=jnp.max(out.e_cut_peak, axis=-2),  # (3,) [rad]
        peak_tip_cut=jnp.max(out.tip_cut_peak, axis=-1),  # [m] same-time tip error
        peak_contour_cut=jnp.max(out.contour_cut_peak, axis=-1),  # [m] normal to the planned path
        min_margin=jnp.min(out.margin, axis=-2),  # (3,) normalised containment margin
        max_eta_ratio=jnp.max(out.eta_ratio, axis=-2),  # (3,) eta over its bound's edge
        max_cost_ratio_joint=jnp.max(ratio, axis=-2),  # (3,)
        max_observer_ratio=jnp.max(out.observer_ratio, axis=-2),  # (3,) over its noise-only l1 bound
        max_mismatch=jnp.max(out.mismatch_peak, axis=-2),  # (3,) |a - qdd| at any substep
        max_observer_part=jnp.max(out.observer_peak, axis=-2),  # (3,) |Kp eps0 + Kv eps1|
        max_eta_peak=jnp.max(out.eta_peak, axis=-2),  # (3,) |eta| at any substep
        # the a-priori tube (exjax.tube): largest |e|, |e_dot| over it at any substep, (2, 3)
        max_tube_ratio=jnp.max(out.tube_ratio, axis=-3),
        max_tube_ratio_after=jnp.max(out.tube_ratio[..., 1:, :, :], axis=-3),  # from t = Ts on
        da_violations=jnp.sum(~out.da_in, axis=(-2, -1)),
        median_cost_ratio=jnp.nanmedian(ratio, axis=(-2, -1)),
        # the cost's floor (monitor.cost_floor): what the best interval Omega_eta could reach
        median_cost_floor_ratio=jnp.nanmedian(out.cost / out.cost_floor, axis=(-2, -1)),
        median_bound_over_floor=jnp.nanmedian(out.cost_bound / out.cost_floor, axis=(-2, -1)),
        # a check that can fail: while eta is inside Omega_eta, a bound below the floor means
        # a set or the floor is wrong (1e-3: the floor's 1 ms quadrature against Omega_eta's finer one)
        floor_above_bound=jnp.sum((out.cost_floor > out.cost_bound * (1 + 1e-3) + 1e-15) & out.eta_in, axis=(-2, -1)),
        # the tightness-profile objectives (exjax.falsify): every step and joint at once
        mean_log_eta_ratio=jnp.mean(jnp.log(out.eta_ratio + 1e-6), axis=(-2, -1)),
        mean_log_edot=jnp.mean(jnp.log(e_dot_abs[..., 1:, :] + 1e-4), axis=(-2, -1)),
        # per control step (n, 3), float32: what the tightness ratios compare across samples
        step_eta=out.eta_peak.astype(jnp.float32),  # the period's largest |eta|
        step_edot=e_dot_abs.astype(jnp.float32),  # true |e_dot| at the step
        step_edot_halfwidth=out.edot_halfwidth.astype(jnp.float32),  # Omega_r's e_dot half-width
        step_eta_halfwidth=out.eta_halfwidth.astype(jnp.float32),  # the period's Omega_eta as the estimator used it
    )


def fine_step_program(model: sim.Model, cfg: Config, spec: sim.LoopSpec, seed_key, n: int, finer: int = 10,
                      timing: dict | None = None):
    """A compiled program: n sample indices -> their reductions with the plant integrated by
    RK4 at a ``finer``-th of the spec's own integrator step (the integration check, A47).
    ``timing``, if given, receives ``fine_compile_s`` (tracing and compiling)."""
    import dataclasses
    import time

    from exjax.config import Integrator

    t0 = time.perf_counter()
    fine = dataclasses.replace(spec, integrator=Integrator.RK4, plant_steps=finer * spec.plant_steps)
    f = jax.jit(jax.vmap(lambda i: reduce_rollout(sim.rollout(model, sample_one(model, cfg, seed_key, i), fine))))
    compiled = f.lower(jnp.zeros(n, int)).compile()
    if timing is not None:
        timing["fine_compile_s"] = time.perf_counter() - t0
    return compiled


_PROGRAMS: dict = {}  # compiled programs of this process, by everything they were traced from


def _signature(tree):
    """What a compiled program taking ``tree`` as an argument depends on: its structure,
    shapes and dtypes, not its values."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves)


def trace_program(model: sim.Model, spec: sim.LoopSpec, sample: sim.Sample, reuse: bool = False):
    """The compiled single-realisation rollout ``(model, sample) -> outputs`` (the worst
    sample's trace). ``reuse``: take the program this process compiled for models and
    samples of the same signature, if any (a second run in one process neither traces nor
    lowers it again). Valid unless the traced code changed in between: the A/B benchmarks,
    which patch the loop's functions, leave it off."""
    key = ("trace", spec, _signature(model), _signature(sample))
    compiled = _PROGRAMS.get(key) if reuse else None
    if compiled is None:
        compiled = _PROGRAMS[key] = jax.jit(sim.rollout, static_argnums=2).lower(model, sample, spec).compile()
    return compiled


class BatchRunner:
    """A compiled, sharded batch: samples [s0, s1) of a seed -> per-sample worst figures.

    The batch axis is spread over ``jax.devices()`` (on CPU, one host device per core
    when the entry point asks XLA for them); one compilation serves every chunk of the
    same size, padded to a multiple of the device count with the chunk's last sample.
    The program takes the model as an argument: with ``reuse``, a runner takes the program
    this process compiled for a model of the same signature, configuration, loop, seed and
    chunk, if any (``_PROGRAMS``: the tuner's validations, a test's repeated runs); valid
    unless the traced code changed in between (the A/B benchmarks patch it: off there).
    """

    def __init__(self, model: sim.Model, cfg: Config, spec: sim.LoopSpec, seed_key, chunk: int,
                 compile_now: bool = True, reuse: bool = False):
        import time

        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        devices = jax.local_devices()  # a multi-process run: each process runs its own chunks
        self.sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        self.model = model
        self.padded = -(-chunk // len(devices)) * len(devices)

        def run(model, idx):
            def one(i):
                s = sample_one(model, cfg, seed_key, i)
                red = reduce_rollout(sim.rollout(model, s, spec))
                red.update(kc_mean=jnp.mean(s.kc), kc_min=jnp.min(s.kc), kc_max=jnp.max(s.kc),
                           rho_mean=jnp.mean(s.rho), rho_min=jnp.min(s.rho), rho_max=jnp.max(s.rho),
                           mass_scale=s.mass_scale, contact_length=s.contact_length)
                return red

            return jax.vmap(one)(idx)

        t0 = time.perf_counter()
        self._key = ("batch", cfg, spec, self.padded, tuple(d.id for d in devices),
                     np.asarray(jax.random.key_data(seed_key)).tobytes(), _signature(model))
        self.compiled = _PROGRAMS.get(self._key) if reuse else None
        if self.compiled is None:
            proto = jax.device_put(jnp.arange(self.padded), self.sharding)
            self._lowered = jax.jit(run).lower(model, proto)
        self.compile_s = time.perf_counter() - t0
        if compile_now:
            self.compile()

    def compile(self):
        """XLA-compile the lowered batch program (releases the GIL: another thread may
        trace or compile meanwhile). ``compile_s`` covers tracing and compiling."""
        import time

        if self.compiled is None:
            t0 = time.perf_counter()
            self.compiled = _PROGRAMS[self._key] = self._lowered.compile()
            self.compile_s += time.perf_counter() - t0
        return self

    def dispatch(self, s0: int, s1: int):
        """Start samples [s0, s1) and return at once (JAX dispatches asynchronously)."""
        idx = np.minimum(np.arange(s0, s0 + self.padded), s1 - 1)
        return self.compiled(self.model, jax.device_put(jnp.asarray(idx), self.sharding))

    @staticmethod
    def fetch(res, s0: int, s1: int):
        """Wait for a dispatched batch; its per-sample figures as NumPy arrays."""
        return {k: np.asarray(v)[: s1 - s0] for k, v in res.items()}

    def __call__(self, s0: int, s1: int):
        return self.fetch(self.dispatch(s0, s1), s0, s1)


def scenario_epsilon(n: int, beta: float) -> float:
    """eps with (1 - eps)^N = beta: violation probability bound at confidence 1 - beta."""
    return float(1.0 - beta ** (1.0 / n)) if n > 0 else float("nan")
