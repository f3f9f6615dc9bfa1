"""Adversarial worst-case search (falsification) through the differentiable closed loop.

A *realisation* is a ``simulate.Sample``: every uncertain input of one dig as arrays
(k_c and rho_s knots, every angle-noise value the loop consumes, the initial error, the
mass scale). The random sampler (``montecarlo.sample_one``) and the searches here make
the same arrays and run the same loop; ``save_realisation`` / ``load_realisation`` keep
one in ``.npz`` so that it re-runs bit for bit.

Searches work in *unit coordinates*: each leaf u in [-1, 1], the realisation
mid + half * u inside the sampler's box (``montecarlo.sample_ranges``), so every point
evaluated lies inside the stated ranges by construction (a box projection after each
gradient step; CMA-ES's own bound transformation). Methods:

The methods themselves are in ``exjax.search``:

- ``random``: the sampler itself, sample = f(seed, index), the baseline;
- ``gradient``: projected Adam ascent (optax) on a smooth version of the objective, many
  starts at once in one compiled, vmapped batch, started from the best of a random pool;
- ``cmaes``: CMA-ES (the ``cma`` package) on the soil knots, the initial state, the mass
  scale and a piecewise-constant parametrisation of the noise (``n_segments`` per joint).

Budgets are in simulation-equivalents: a forward rollout of one sample in the forward
evaluator counts 1, a forward-and-backward one counts its measured time over that
(``Evaluator.grad_cost``). The value reported is always the exact objective of a plain
forward run (``montecarlo.reduce_rollout``), never the smooth surrogate.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from exjax import montecarlo as mc
from exjax import simulate as sim
from exjax.config import Config
from exjax.records import PREMISES


def smooth_max(x, t):
    """t * logsumexp(x / t) over all elements: >= max(x), within t * log(x.size)."""
    return t * jax.scipy.special.logsumexp(x.ravel() / t)


@dataclasses.dataclass(frozen=True)
class Objective:
    """One scalar of a rollout. ``exact(red)`` from the per-sample reduction, in ``unit``;
    ``score`` maps it so that larger is worse (the searches maximise it); ``smooth(out)``
    is a differentiable surrogate of the score from the per-step arrays; ``falsified(red)``
    says whether the realisation broke the guarantee (None: a tracking objective)."""

    name: str
    unit: str
    sense: str  # "max": larger is worse; "min": smaller is worse
    exact: Callable
    smooth: Callable
    falsified: Callable | None = None
    column: int | None = None  # a single-premise objective's premise_ratios column (``_premise``)

    def score(self, value):
        return value if self.sense == "max" else -value


def premise_smooth(out, column):
    """The single-premise objectives' surrogate: smooth_max of one premise_ratios column
    (``column`` may be traced, so one gradient program serves them all: ``Evaluator.grad_fn``)."""
    return smooth_max(jnp.take(out.premise_ratios, column, axis=1), 0.005)


def _joint(j, name):
    return Objective(name, "deg", "max", lambda r: jnp.rad2deg(r["peak_e_sub"][..., j]),
                     lambda o: smooth_max(jnp.rad2deg(o.e_peak[:, j]), 0.02))


OBJECTIVES = {
    "boom": _joint(0, "boom"),
    "stick": _joint(1, "stick"),
    "bucket": _joint(2, "bucket"),
    "digging": Objective("digging", "cm", "max", lambda r: 100 * r["peak_tip_sub"],
                         lambda o: smooth_max(100 * o.tip_err_peak, 0.05)),
    # the set lost the true state where the analyser's containment check fails
    "containment": Objective("containment", "margin", "min", lambda r: jnp.min(r["min_margin"], axis=-1),
                             lambda o: smooth_max(-o.margin, 0.01),
                             lambda r: r["containment_violations"] > 0),
    "eta": Objective("eta", "ratio", "max", lambda r: jnp.max(r["max_eta_ratio"], axis=-1),
                     lambda o: smooth_max(o.eta_ratio, 0.005),
                     lambda r: jnp.max(r["max_eta_ratio"], axis=-1) > 1.0 + 1e-9),
    "cost": Objective("cost", "ratio", "max", lambda r: r["max_cost_ratio"],
                      lambda o: smooth_max(o.cost / o.cost_bound, 0.005),
                      lambda r: r["cost_violations"] > 0),
    # the a-priori tube from the second period on (in the first it is the initial set)
    "tube": Objective("tube", "ratio", "max", lambda r: jnp.max(r["max_tube_ratio_after"], axis=(-2, -1)),
                      lambda o: smooth_max(jnp.max(o.tube_ratio[1:], axis=(-2, -1)), 0.005),
                      lambda r: jnp.max(r["max_tube_ratio"], axis=(-2, -1)) > 1.0 + 1e-9),
    # the stated premises (observer error, payload error and cap, depth, |a|, |m| <= M):
    # the largest realised value over its bound; above 1 the guarantee's premise broke
    "premise": Objective("premise", "ratio", "max", lambda r: r["max_premise_ratio"],
                         lambda o: smooth_max(o.premise_ratio, 0.005),
                         lambda r: r["max_premise_ratio"] > 1.0 + 1e-9),
    # the payload-error premise alone (A54, A55): |true - estimated payload| over its premise
    # per period, at every substep; above 1 it broke ("premise" attacks it only among the others)
    # (records.PREMISES' column 2, the same ratio: it shares the single-premise objectives' program)
    "payload": Objective("payload", "ratio", "max", lambda r: r["max_payload_err_ratio"],
                         lambda o: premise_smooth(o, 2), lambda r: r["max_payload_err_ratio"] > 1.0 + 1e-9, column=2),
    # the inner observer's |Kp eps0 + Kv eps1| over its noise-only l1 bound (diagnostic:
    # the mismatch- and initial-error-driven parts may add to it, so > 1 is no violation)
    "observer": Objective("observer", "ratio", "max", lambda r: jnp.max(r["max_observer_ratio"], axis=-1),
                          lambda o: smooth_max(o.observer_ratio, 0.005)),
    # the tightness profiles (issue 11): the ratios are medians over control steps of a bound
    # over the worst found at that step, so one realisation that pushes |eta| toward its
    # bound, or the true |e_dot| up, at every step at once lowers them most (a mean of logs:
    # every step counts, none dominates)
    "eta_profile": Objective("eta_profile", "mean log ratio", "max", lambda r: r["mean_log_eta_ratio"],
                             lambda o: jnp.mean(jnp.log(o.eta_ratio + 1e-6))),
    "edot_profile": Objective("edot_profile", "mean log rad/s", "max", lambda r: r["mean_log_edot"],
                              lambda o: jnp.mean(jnp.log(jnp.abs(o.e_dot[1:]) + 1e-4))),
}


def _premise(i, name):
    """One stated premise alone (records.PREMISES[i]): its largest realised value over its
    bound; above 1 it broke. "premise" attacks their max, whose gradient follows whichever
    premise is nearest its bound, so the others are searched apart."""
    return Objective(name, "ratio", "max", lambda r: r["max_premise_ratios"][..., i],
                     lambda o: premise_smooth(o, i), lambda r: r["max_premise_ratios"][..., i] > 1.0 + 1e-9,
                     column=i)


# every premise but the payload error's, which "payload" searches
OBJECTIVES.update({f"premise_{n}": _premise(i, f"premise_{n}") for i, n in enumerate(PREMISES) if n != "payload_error"})
TRACKING = ("boom", "stick", "bucket", "digging")
PREMISE_PROGRAM = "premise column"  # the key of the single-premise objectives' shared gradient program
METHODS = ("gradient", "cmaes", "random")


# ---------------------------------------------------------------- the box and unit coordinates
def box(cfg: Config, model: sim.Model, spec: sim.LoopSpec):
    """(mid, half) Samples: the realisation box is mid +- half, leaf by leaf."""
    r = mc.sample_ranges(cfg)
    k = model.knots_x.shape[0]
    nz = (spec.n_steps, sim.n_noise(spec), 3)
    noise_half = np.broadcast_to(np.asarray(model.noise_true), nz)

    def mh(lo, hi, shape):
        lo, hi = np.broadcast_to(np.asarray(lo, float), shape), np.broadcast_to(np.asarray(hi, float), shape)
        return 0.5 * (lo + hi), 0.5 * (hi - lo)

    kc, rho = mh(*r["kc"], (k,)), mh(*r["rho"], (k,))
    x0 = mh(np.broadcast_to(r["x0"][0], (3, 2)), np.broadcast_to(r["x0"][1], (3, 2)), (3, 2))
    ms = mh(*r["mass_scale"], (3,))
    cl = mh(*r["contact_length"], ())
    mid = sim.Sample(kc=kc[0], rho=rho[0], noise=np.zeros(nz), x0=x0[0], mass_scale=ms[0], contact_length=cl[0])
    half = sim.Sample(kc=kc[1], rho=rho[1], noise=np.array(noise_half), x0=x0[1], mass_scale=ms[1],
                      contact_length=cl[1])
    return mid, half


def from_unit(mid, half, u):
    return jax.tree_util.tree_map(lambda m, h, x: m + h * x, mid, half, u)


def to_unit(mid, half, s):
    return jax.tree_util.tree_map(lambda m, h, x: jnp.where(h > 0, (x - m) / jnp.where(h > 0, h, 1.0), 0.0),
                                  mid, half, s)


def inside(mid, half, s, rtol=1e-12) -> bool:
    """Every leaf of the realisation s within its range (round-off allowance rtol)."""
    ok = jax.tree_util.tree_map(lambda m, h, x: bool(np.all(np.abs(np.asarray(x) - m) <= h * (1 + rtol) + 1e-300)),
                                mid, half, s)
    return all(jax.tree_util.tree_leaves(ok))


# ---------------------------------------------------------------- saving
FIELDS = ("kc", "rho", "noise", "x0", "mass_scale", "contact_length")


def save_realisation(path, s: sim.Sample, **meta):
    """A realisation as .npz (float64 arrays, exact), with scalar or string metadata."""
    np.savez(path, **{f: np.asarray(getattr(s, f)) for f in FIELDS}, **{f"meta_{k}": v for k, v in meta.items()})


def load_realisation(path):
    """(Sample, metadata dict) from ``save_realisation``'s file. A file saved before the
    contact length was sampled (A59) loads at the one value it ran at (``LATER_KEYS``)."""
    from exjax.config import LATER_KEYS

    with np.load(path) as z:
        old = {"contact_length": LATER_KEYS["contact_length"]}
        s = sim.Sample(**{f: jnp.asarray(z[f] if f in z.files else old[f]) for f in FIELDS})
        meta = {k[5:]: z[k].item() for k in z.files if k.startswith("meta_")}
    return s, meta


# ---------------------------------------------------------------- compiled evaluators
class Evaluator:
    """Compiled, sharded batches of one configuration: exact objective values of B
    realisations (``forward``), and the smooth score with its gradient in unit
    coordinates for S of them (``grad``). One compilation for ``forward``, and one ``grad``
    program per objective, except that the single-premise objectives share one."""

    def __init__(self, model: sim.Model, cfg: Config, spec: sim.LoopSpec, batch: int = 32, starts: int = 8,
                 remat: bool = False):
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        self.model, self.cfg, self.spec = model, cfg, spec
        devices = jax.local_devices()  # in a multi-process run, process 0 searches on its own devices
        nd = len(devices)
        self.batch, self.starts = -(-batch // nd) * nd, -(-starts // nd) * nd
        self.sharding = NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))
        self.mid, self.half = box(cfg, model, spec)
        self.grad_spec = dataclasses.replace(spec, remat=remat)
        self._fwd = jax.jit(jax.vmap(lambda m, s: self.reduce(sim.rollout(m, s, spec)), (None, 0)))
        self._grad = {}
        self.grad_cost = None

    @staticmethod
    def reduce(out):
        return mc.reduce_rollout(out)

    def _put(self, tree):
        return jax.device_put(tree, self.sharding)

    def forward(self, samples: sim.Sample):
        """Per-sample reductions (NumPy) of a batch of at most ``batch`` realisations."""
        n = samples.kc.shape[0]
        pad = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], self.batch - n, 0)]), samples)
        red = self._fwd(self.model, self._put(pad))
        return {k: np.asarray(v)[:n] for k, v in red.items()}

    def grad_fn(self, objective: Objective):
        """The jitted, vmapped ``(u, column) -> ((score, reduction), gradient)`` of an objective.
        The single-premise objectives (``Objective.column``) share one program, their column
        an argument: a search of several of them compiles it once (each compile took 84-141 s)."""
        shared = objective.column is not None
        key = PREMISE_PROGRAM if shared else objective.name
        if key not in self._grad:
            smooth = premise_smooth if shared else (lambda out, column: objective.smooth(out))

            def loss(u, column):
                out = sim.rollout(self.model, from_unit(self.mid, self.half, u), self.grad_spec)
                return smooth(out, column), self.reduce(out)

            vg = jax.vmap(jax.value_and_grad(loss, has_aux=True), (0, None))
            self._grad[key] = jax.jit(vg)
        return self._grad[key]

    def grad(self, objective: Objective, u: sim.Sample):
        """(smooth scores (S,), reductions, gradients in unit coordinates) for S starts."""
        column = jnp.asarray(-1 if objective.column is None else objective.column)
        (val, red), g = self.grad_fn(objective)(self._put(u), column)
        g = jax.tree_util.tree_map(lambda x: jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0), g)
        return np.asarray(val), {k: np.asarray(v) for k, v in red.items()}, g

    def measure_grad_cost(self, objective: Objective, reps: int = 2):
        self.grad_cost, self.forward_s_per_sample = measure_grad_cost(self, objective, reps)
        return self.grad_cost

    def random_samples(self, seed: int, n: int, start: int = 0):
        key = jax.random.key(seed)
        return jax.vmap(lambda i: mc.sample_one(self.model, self.cfg, key, i, self.spec))(jnp.arange(start, start + n))


def measure_grad_cost(ev, objective: Objective, reps: int = 2):
    """(simulation-equivalents of one gradient evaluation, forward seconds per sample):
    seconds per sample of forward+backward over seconds per sample of forward, each the
    median of ``reps`` warm calls at the batch sizes the searches use (``ev.starts`` and
    ``ev.batch``)."""
    x = ev.random_samples(0, max(ev.batch, ev.starts))
    u = jax.tree_util.tree_map(lambda a: a[: ev.starts], to_unit(ev.mid, ev.half, x))
    x = jax.tree_util.tree_map(lambda a: a[: ev.batch], x)
    ev.forward(x)
    jax.block_until_ready(ev.grad(objective, u)[2])
    tf, tg = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        ev.forward(x)
        tf.append((time.perf_counter() - t0) / ev.batch)
        t0 = time.perf_counter()
        jax.block_until_ready(ev.grad(objective, u)[2])
        tg.append((time.perf_counter() - t0) / ev.starts)
    return float(np.median(tg) / np.median(tf)), float(np.median(tf))




def replay(model: sim.Model, spec: sim.LoopSpec, s: sim.Sample, fn=None):
    """A plain forward run of one realisation: (per-step outputs, reduction), NumPy."""
    fn = fn or jax.jit(sim.rollout, static_argnums=2)
    out = fn(model, s, spec)
    red = {k: np.asarray(v) for k, v in mc.reduce_rollout(out).items()}
    return sim.as_arrays(out), red


def objective_worsts(red, controller: str = "paper"):
    """{objective: worst exact value over the finite samples of a reduction} (None if none)."""
    out = {}
    ok = np.asarray(red["finite"]).astype(bool)
    for k, o in OBJECTIVES.items():
        if k in ("containment", "cost") and controller == "pd":
            continue
        v = np.asarray(o.exact(red), float)
        good = ok & np.isfinite(v)
        out[k] = (float(np.max(v[good]) if o.sense == "max" else np.min(v[good]))) if good.any() else None
    return out


class FunctionEvaluator:
    """The searches' interface (``forward``, ``grad``, ``random_samples``) for any
    function of a realisation pytree in the box mid +- half: ``reduce(x)`` gives a dict
    with "finite" and whatever the objective reads; ``smooth(x)`` the surrogate score.
    Serves small problems whose worst case is known in closed form (tests)."""

    def __init__(self, reduce, smooth, mid, half, batch: int = 16, starts: int = 4):
        self.mid, self.half, self.batch, self.starts = mid, half, batch, starts
        self._fwd = jax.jit(jax.vmap(reduce))
        self._grad = jax.jit(jax.vmap(jax.value_and_grad(lambda u: (smooth(from_unit(mid, half, u)),
                                                                    reduce(from_unit(mid, half, u))),
                                                         has_aux=True)))
        self.grad_cost = None

    def forward(self, x):
        return {k: np.asarray(v) for k, v in self._fwd(x).items()}

    def grad(self, objective, u):
        (val, red), g = self._grad(u)
        return np.asarray(val), {k: np.asarray(v) for k, v in red.items()}, g

    def measure_grad_cost(self, objective, reps: int = 3):
        self.grad_cost = max(1.0, measure_grad_cost(self, objective, reps)[0])
        return self.grad_cost

    def random_samples(self, seed: int, n: int, start: int = 0):
        key = jax.random.key(seed)

        def one(i):
            leaves, tree = jax.tree_util.tree_flatten(self.mid)
            keys = jax.random.split(jax.random.fold_in(key, i), len(leaves))
            u = [jax.random.uniform(k, jnp.shape(m), minval=-1.0, maxval=1.0) for k, m in zip(keys, leaves)]
            return from_unit(self.mid, self.half, jax.tree_util.tree_unflatten(tree, u))

        return jax.vmap(one)(jnp.arange(start, start + n))
