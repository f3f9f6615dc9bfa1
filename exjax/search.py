"""The search methods of the falsification (``exjax.falsify`` has the objectives, the box
and the evaluator): random sampling, projected-gradient ascent (optax) from a random pool,
CMA-ES (the ``cma`` package), and the worst-case study's adversarial extension
(``adversarial_from``). Each run stays within its budget of simulation-equivalents and
reports the exact objective of plain forward runs."""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from exjax import kinematics as kin
from exjax import montecarlo as mc
from exjax import simulate as sim
from exjax.config import Config
from exjax.falsify import FIELDS, OBJECTIVES, Evaluator, Objective, from_unit, to_unit


@dataclasses.dataclass
class RunResult:
    best_value: float  # exact, in the objective's unit (nan if every evaluation failed)
    best: sim.Sample | None
    history: list  # (simulation-equivalents used, best exact value so far)
    sims_used: float
    sims_to_falsify: float | None
    failed_evaluations: int
    wall_s: float


def save_run(path, res: RunResult):
    """One search run as .npz, exactly (the worst realisation in float64), for a process
    that runs it to hand it to the one that summarises."""
    best = {} if res.best is None else {f"best_{f}": np.asarray(getattr(res.best, f)) for f in FIELDS}
    np.savez(path, best_value=res.best_value, history=np.asarray(res.history, float).reshape(-1, 2),
             sims_used=res.sims_used, sims_to_falsify=np.nan if res.sims_to_falsify is None else res.sims_to_falsify,
             failed_evaluations=res.failed_evaluations, wall_s=res.wall_s, **best)


def load_run(path) -> RunResult:
    with np.load(path) as z:
        best = (sim.Sample(**{f: jnp.asarray(z[f"best_{f}"]) for f in FIELDS}) if f"best_{FIELDS[0]}" in z.files
                else None)
        to_f = float(z["sims_to_falsify"])
        return RunResult(float(z["best_value"]), best, [(float(a), float(b)) for a, b in z["history"]],
                         float(z["sims_used"]), None if np.isnan(to_f) else to_f, int(z["failed_evaluations"]),
                         float(z["wall_s"]))


class _Tracker:
    def __init__(self, objective: Objective, budget: float, stop_on_falsify: bool = False):
        self.obj, self.budget, self.stop = objective, budget, stop_on_falsify
        self.sims, self.best_score, self.best, self.history = 0.0, -np.inf, None, []
        self.to_falsify, self.failed = None, 0

    def add(self, red, samples, cost_each: float, sequential: bool = False):
        """Account for a batch of evaluations (their reductions and realisations)."""
        vals = np.asarray(self.obj.exact(red), float)
        ok = np.asarray(red["finite"]) & np.isfinite(vals)
        self.failed += int(np.sum(~ok))
        score = np.where(ok, np.asarray(self.obj.score(vals)), -np.inf)
        n = len(vals)
        if self.obj.falsified is not None and self.to_falsify is None:
            # a rollout that diverges inside the ranges breaks the guarantee as surely as a
            # bound violation (the analyser counts failed samples against it)
            bad = np.asarray(self.obj.falsified(red)) | ~np.asarray(red["finite"]).astype(bool)
            if bad.any():  # random draws are sequential: the index counts; a batch counts whole
                self.to_falsify = self.sims + (int(np.argmax(bad)) + 1 if sequential else n) * cost_each
        self.sims += n * cost_each
        i = int(np.argmax(score))
        if score[i] > self.best_score:
            self.best_score = float(score[i])
            self.best = jax.tree_util.tree_map(lambda a: np.asarray(a[i]), samples)
        self.history.append((self.sims, self.value()))

    def value(self):
        return float(self.obj.score(self.best_score)) if np.isfinite(self.best_score) else float("nan")

    def left(self):
        """Simulation-equivalents left (none once falsified, when the run stops there)."""
        return 0.0 if (self.stop and self.to_falsify is not None) else self.budget - self.sims

    def result(self, t0):
        return RunResult(self.value(), self.best, self.history, self.sims, self.to_falsify, self.failed,
                         time.perf_counter() - t0)


def run_random(ev: Evaluator, objective: Objective, budget: float, seed: int, stop_on_falsify: bool = False,
               **_) -> RunResult:
    """The sampler's realisations seed, index 0, 1, ... up to the budget."""
    t0, tr, i = time.perf_counter(), _Tracker(objective, budget, stop_on_falsify), 0
    while tr.left() >= 1:
        n = int(min(ev.batch, tr.left()))
        s = ev.random_samples(seed, n, i)
        tr.add(ev.forward(s), s, 1.0, sequential=True)
        i += n
    return tr.result(t0)


def run_gradient(ev: Evaluator, objective: Objective, budget: float, seed: int, pool_fraction: float = 0.1,
                 lr: float = 0.2, progress: Callable | None = None, stop_on_falsify: bool = False,
                 **_) -> RunResult:
    """Projected Adam ascent from the best of a random pool (pool_fraction of the budget),
    ``ev.starts`` starts in one batch, until the budget is spent. With pool_fraction = 0
    every start is the nominal realisation (mid-range soil, no noise, no initial error)
    moved by a seeded 5 % of its box, the starts differing also in their step size
    (lr x 2^-2 ... 2^1): the gradient's own power, with no random draw to lean on."""
    t0, tr = time.perf_counter(), _Tracker(objective, budget, stop_on_falsify)
    cost = ev.grad_cost if ev.grad_cost is not None else ev.measure_grad_cost(objective)
    if pool_fraction <= 0:
        leaves, tree = jax.tree_util.tree_flatten(ev.mid)
        keys = jax.random.split(jax.random.key(seed), len(leaves))
        u = jax.tree_util.tree_unflatten(tree, [0.05 * jax.random.uniform(k, (ev.starts,) + jnp.shape(m), minval=-1.0,
                                                                           maxval=1.0) for k, m in zip(keys, leaves)])
        ascend(ev, objective, u, tr, cost, lr * 2.0 ** np.linspace(-2.0, 1.0, ev.starts), progress)
        return tr.result(t0)
    n_pool = max(ev.starts, int(pool_fraction * budget))
    n_pool = min(n_pool, max(ev.starts, int(budget - cost * ev.starts)))
    pool, scores, i = [], [], 0
    while i < n_pool and tr.left() > 0:
        n = min(ev.batch, n_pool - i)
        s = ev.random_samples(seed, n, i)
        red = ev.forward(s)
        tr.add(red, s, 1.0, sequential=True)
        v = np.asarray(objective.exact(red), float)
        scores.append(np.where(np.asarray(red["finite"]) & np.isfinite(v), objective.score(v), -np.inf))
        pool.append(s)
        i += n
    if tr.left() <= 0:  # falsified in the pool
        return tr.result(t0)
    pool = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *pool)
    top = np.argsort(-np.concatenate(scores), kind="stable")[: ev.starts]
    u = to_unit(ev.mid, ev.half, jax.tree_util.tree_map(lambda a: a[top], pool))
    ascend(ev, objective, u, tr, cost, lr, progress)
    return tr.result(t0)


def ascend(ev: Evaluator, objective: Objective, u, tr: "_Tracker", cost: float, lr=0.2,
           progress: Callable | None = None):
    """Projected Adam ascent (optax) of ``ev.starts`` starts u (unit coordinates) on the
    smooth score while the tracker's budget lasts; ``lr`` a step size or one per start.
    Returns each start's best iterate (a realisation, by its exact score) and that
    score, (S,)."""
    import optax

    lrs = jnp.broadcast_to(jnp.asarray(lr, float), (ev.starts,))
    opt = optax.chain(optax.scale_by_adam(),
                      optax.stateless(lambda g, _: jax.tree_util.tree_map(
                          lambda x: -x * lrs.reshape((-1,) + (1,) * (x.ndim - 1)), g)))  # optax.adam's sign
    state = opt.init(u)
    lower = jax.tree_util.tree_map(lambda a: -1.0, u)
    upper = jax.tree_util.tree_map(lambda a: 1.0, u)
    best_u, best_sc = u, np.full(ev.starts, -np.inf)
    while tr.left() >= cost * ev.starts:
        _, red, g = ev.grad(objective, u)
        tr.add(red, from_unit(ev.mid, ev.half, u), cost)
        v = np.asarray(objective.exact(red), float)
        sc = np.where(np.asarray(red["finite"]) & np.isfinite(v), objective.score(v), -np.inf)
        better = sc > best_sc
        best_sc = np.where(better, sc, best_sc)
        best_u = jax.tree_util.tree_map(
            lambda b, x: jnp.where(jnp.asarray(better).reshape((-1,) + (1,) * (x.ndim - 1)), x, b), best_u, u)
        if progress:
            progress(tr)
        step, state = opt.update(jax.tree_util.tree_map(jnp.negative, g), state, u)  # ascent
        u = optax.projections.projection_box(optax.apply_updates(u, step), lower, upper)
    return from_unit(ev.mid, ev.half, best_u), best_sc


def lowdim_to_unit(ev: Evaluator, z, n_segments: int):
    """Unit-coordinate realisation from CMA-ES's vector z in [-1, 1]^d: the soil knots,
    the initial error, the mass scale, the contact length, and the noise piecewise
    constant over ``n_segments`` equal parts of the dig per joint."""
    k = ev.mid.kc.shape[0]
    nz = ev.mid.noise.shape
    z = np.asarray(z)
    parts = np.split(z, np.cumsum([k, k, 6, 3, 1]))
    total = nz[0] * nz[1]
    seg = (np.arange(total) * n_segments) // total
    noise = parts[5].reshape(n_segments, 3)[seg].reshape(nz)
    return sim.Sample(kc=parts[0], rho=parts[1], noise=noise, x0=parts[2].reshape(3, 2), mass_scale=parts[3],
                      contact_length=parts[4][0])


def run_cmaes(ev: Evaluator, objective: Objective, budget: float, seed: int, n_segments: int = 20,
              sigma0: float = 0.5, stop_on_falsify: bool = False, **_) -> RunResult:
    """CMA-ES (``cma``) on the low-dimensional parametrisation, population ``ev.batch``,
    minimising minus the exact score; bounds by its BoundTransform (every candidate
    evaluated lies in the box)."""
    import cma

    t0, tr = time.perf_counter(), _Tracker(objective, budget, stop_on_falsify)
    k = ev.mid.kc.shape[0]
    dim = 2 * k + 6 + 3 + 1 + 3 * n_segments
    es = cma.CMAEvolutionStrategy(np.zeros(dim), sigma0, {"bounds": [-1.0, 1.0], "popsize": ev.batch,
                                                          "seed": seed + 1, "verbose": -9})
    while tr.left() >= ev.batch:
        zs = es.ask()
        units = [lowdim_to_unit(ev, z, n_segments) for z in zs]
        s = from_unit(ev.mid, ev.half, jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *units))
        red = ev.forward(s)
        tr.add(red, s, 1.0)
        v = np.asarray(objective.exact(red), float)
        sc = np.where(np.asarray(red["finite"]) & np.isfinite(v), objective.score(v), -1e30)
        es.tell(zs, list(-sc))
    return tr.result(t0)


RUNNERS = {"random": run_random, "gradient": run_gradient, "cmaes": run_cmaes}


def adversarial_from(model: sim.Model, cfg: Config, spec: sim.LoopSpec, seed_key, red_random, k: int,
                     objective: str, budget: float, lr: float = 0.2, extra=None):
    """K searched realisations: gradient ascent on ``objective`` from the K worst random
    samples of a run (seed_key, their reductions ``red_random``), within ``budget``
    simulation-equivalents in all; with ``extra`` = (reductions, realisations), say earlier
    searched and constructed ones, from the K worst of both (``start_indices``: -1 - row for
    an extra one). Returns (reductions of the K, the K realisations, facts about the search)."""
    obj = OBJECTIVES[objective]
    ev = Evaluator(model, cfg, spec, batch=k, starts=k)

    def scores(red):
        v = np.asarray(obj.exact(red), float)
        return np.where(np.asarray(red["finite"]).astype(bool) & np.isfinite(v), obj.score(v), -np.inf)

    sc = scores(red_random)
    n_random = len(sc)
    if extra is not None:
        sc = np.concatenate([sc, scores(extra[0])])
    # the starts are rounded up to a multiple of the device count: the extra ones are the
    # next-worst distinct samples (searched too, but only the K asked for are kept)
    top = np.argsort(-sc, kind="stable")[: ev.starts]
    top = np.concatenate([top, np.repeat(top[-1:], ev.starts - len(top))])
    starts = jax.vmap(lambda i: mc.sample_one(model, cfg, seed_key, i, spec))(jnp.asarray(np.where(top < n_random,
                                                                                                 top, 0)))
    if extra is not None and np.any(top >= n_random):  # an earlier realisation where it is worse
        rows = np.clip(top - n_random, 0, None)
        starts = jax.tree_util.tree_map(
            lambda a, x: jnp.where(jnp.asarray(top >= n_random).reshape((-1,) + (1,) * (a.ndim - 1)),
                                   jnp.asarray(np.asarray(x)[rows]), a), starts, extra[1])
    cost = ev.measure_grad_cost(obj)
    tr = _Tracker(obj, budget)
    best, _ = ascend(ev, obj, to_unit(ev.mid, ev.half, starts), tr, cost, lr)
    red = ev.forward(best)
    n = min(k, len(top))
    red = {key: val[:n] for key, val in red.items()}
    best = jax.tree_util.tree_map(lambda a: np.asarray(a[:n]), best)
    facts = dict(objective=objective, k=n, budget=budget, sims_used=tr.sims, grad_cost_sims=cost,
                 start_indices=[int(i) if i < n_random else -1 - int(i - n_random) for i in top[:n]],
                 steps=len(tr.history), starts_searched=ev.starts)
    if not tr.history:
        facts["warning"] = (f"no gradient step fitted the budget ({budget} < {cost:.1f} x {ev.starts} starts): "
                            f"these are the {n} worst random samples, not searched ones")
    return red, best, facts


def worst_noise_from(model: sim.Model, cfg: Config, spec: sim.LoopSpec, seed_key, red_random,
                     stepmax=None, extra=None, top_e: int = 4, batch: int = 32, eta_both_signs: bool = False,
                     relay: bool = False):
    """Constructed noise (``exjax.worst_noise``) on the samples worst at each target, their
    soil, initial error and the rest of their noise kept:
    - eta: at every control step k >= 1 and joint j, the sample with the largest |eta_j| in
      period k, every joint's noise pattern aimed at its own largest |eta| in that period;
    - edot: the same with the true |e_dot| at step k (the edot ratio's quantity);
    - e: the ``top_e`` samples with the largest peak |e_j| per joint, the pattern on joint j
      alone, aimed where |e_j| plus what the pattern can add is largest, with either sign.
    The eta and e_dot patterns take the sign the quantity had at the target. The samples are the random ones
    (seed_key, their reductions ``red_random``) and ``extra`` = (reductions, realisations),
    say the searched ones, where one of those is worse. ``stepmax``: {step_eta, step_edot and
    argmax_ of each: (n_steps, 3)} the random samples' per-step maxima and the samples
    attaining them, where ``red_random`` holds the per-step arrays no longer (a worst-case
    run keeps only their maxima). ``relay``: also, at every control step k >= 1 in the cut and joint j,
    on the sample with the largest |eta_j| in period k, every joint's observer rate error aimed at the
    substep of that |eta_j| with the signs that turn the estimated tip velocity against the plan's
    (``worst_noise.relay_signs``). Returns (reductions, realisations, facts) as ``adversarial_from``."""
    from exjax import worst_noise as wn

    if not spec.two_rate:
        raise ValueError("the constructed noise needs the two-rate loop (its inner observer)")
    t0 = time.perf_counter()
    ns, dt = spec.n_sub, spec.ts / spec.n_sub
    g = model.ctrl.gains
    taps = wn.responses(cfg.observer_alpha, cfg.observer_beta, np.asarray(g.kp), np.asarray(g.kv), dt,
                        spec.n_steps * ns)
    if relay:
        taps["relay"] = wn.rate_taps(cfg.observer_alpha, cfg.observer_beta, dt, spec.n_steps * ns)

    def worst_of(red):  # {key: (value, index)} each (n_steps, 3), and the peak |e| (N, 3)
        ok = np.asarray(red["finite"]).astype(bool)
        out = {k: (np.max(np.where(ok[:, None, None], np.asarray(red[k], float), -np.inf), axis=0), i)
               for k, i in mc.step_argmax(red).items()}
        return out, np.where(ok[:, None], np.asarray(red["peak_e_sub"], float), -np.inf)

    rand, pe = worst_of(red_random)
    for key in ("step_eta", "step_edot"):
        if key not in rand:
            if not stepmax or f"argmax_{key}" not in stepmax:
                raise ValueError(f"worst_noise needs the samples attaining each step's {key} (per-step arrays "
                                 "or stepmax)")
            rand[key] = (np.asarray(stepmax[key], float), np.asarray(stepmax[f"argmax_{key}"]))
    ids = [("random", i) for i in range(pe.shape[0])]
    if extra is not None:  # base ids: ("random", sample index) or ("extra", row)
        xw, xpe = worst_of(extra[0])
        for key, (v, i) in xw.items():
            rv, ri = rand[key]
            rand[key] = (np.maximum(v, rv), np.where(v > rv, i + pe.shape[0], ri))
        pe = np.concatenate([pe, xpe])
        ids += [("extra", i) for i in range(xpe.shape[0])]
    plan = []  # (base id, quantity, control step or None, the one joint aimed at and its sign, or None)
    for key, q in (("step_eta", "eta"), ("step_edot", "edot")):
        best = rand[key][1]
        plan += [(ids[int(best[k, j])], q, k, None) for k in range(1, spec.n_steps) for j in range(3)]
        if q == "eta" and eta_both_signs:  # also against the sign eta had at the target
            plan += [(ids[int(best[k, j])], q, k, "flip") for k in range(1, spec.n_steps) for j in range(3)]
        if q == "eta" and relay:  # the relay, where the plan is in the cut
            cut = np.asarray(model.ref.in_cut)
            plan += [(ids[int(best[k, j])], "relay", k, j) for k in range(1, spec.n_steps)
                     for j in range(3) if cut[k * ns:(k + 1) * ns].any()]
    # e: one joint at a time and both signs (through the arm's coupling and the soil, a pattern
    # on every joint at once, or the sign e had at the target, added less in trials)
    plan += [(ids[int(i)], "e", None, (j, sg)) for j in range(3) for i in np.argsort(-pe[:, j], kind="stable")[:top_e]
             for sg in (1.0, -1.0)]
    plan = list(dict.fromkeys(plan))
    bases = sorted({p[0] for p in plan})
    spec_d = dataclasses.replace(spec, diagnostics=True)

    def per_substep(s):
        o = sim.rollout(model, s, spec_d)
        return dict(eta=o.eta_sub, e=o.e_sub, edot=o.edot_sub)

    replay_fn = jax.jit(jax.vmap(per_substep))
    sample = jax.jit(jax.vmap(lambda i: mc.sample_one(model, cfg, seed_key, i, spec)))
    rand_ids = [i for src, i in bases if src == "random"]
    drawn = (jax.tree_util.tree_map(np.asarray, sample(jnp.asarray(rand_ids))) if rand_ids else None)
    base_s = {("random", i): jax.tree_util.tree_map(lambda a: a[n], drawn) for n, i in enumerate(rand_ids)}
    base_s.update({b: jax.tree_util.tree_map(lambda a: np.asarray(a[b[1]]), extra[1]) for b in bases
                   if b[0] == "extra"})
    chunks = [bases[i:i + batch] for i in range(0, len(bases), batch)]
    base_q = {}
    for c in chunks:
        padded = c + [c[-1]] * (batch - len(c))
        s = jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *[base_s[b] for b in padded])
        q = {k: np.asarray(v) for k, v in replay_fn(s).items()}
        for n, b in enumerate(c):
            base_q[b] = {k: v[n] for k, v in q.items()}
    realisations = []
    for b, q, k, one in plan:
        if q == "edot":  # e_dot at step k: the state at the start of period k's first substep
            t = np.full(3, k * ns)
            sgn = np.sign(base_q[b]["edot"].reshape(-1, 3)[k * ns])
            sgn = np.where(sgn == 0, 1.0, sgn)
        elif q == "e":  # over the dig: where the base's |e| and what the pattern can add are largest together
            t, sgn = wn.targets(base_q[b][q], None, wn.reach(taps[q], spec.n_steps * ns, model.noise_true))
            sgn = np.full(3, one[1])
        elif q == "relay":  # every joint at the substep of the aimed joint's largest |eta| in period k
            t = np.full(3, wn.targets(base_q[b]["eta"], k)[0][one])
            sgn = wn.relay_signs(kin.tip_jacobian(model.arm_nom, model.ref.q[t[0]]), model.ref.qd[t[0]])
        else:
            t, sgn = wn.targets(base_q[b][q], k)
            sgn = -sgn if one == "flip" else sgn
        noise = wn.construct(base_s[b].noise, taps[q], t, sgn, np.asarray(model.noise_true),
                             (0, 1, 2) if one in (None, "flip") or q == "relay" else (one[0],))
        realisations.append(dataclasses.replace(base_s[b], noise=noise))
    stack = jax.tree_util.tree_map(lambda *a: np.stack(a), *realisations)
    ev = Evaluator(model, cfg, spec, batch=batch, starts=1)
    reds = []
    for i in range(0, len(realisations), ev.batch):
        part = jax.tree_util.tree_map(lambda a: jnp.asarray(a[i:i + ev.batch]), stack)
        reds.append(ev.forward(part))
    red = {key: np.concatenate([r[key] for r in reds]) for key in reds[0]}
    facts = dict(objective="worst_noise", k=len(plan), budget=float(len(plan) + len(chunks) * batch),
                 sims_used=float(len(plan) + len(chunks) * batch), grad_cost_sims=0.0,
                 start_indices=[p[0][1] if p[0][0] == "random" else -1 - p[0][1] for p in plan], steps=1,
                 starts_searched=len(bases), bases_searched=sum(1 for b in bases if b[0] == "extra"),
                 targets={q: sum(1 for p in plan if p[1] == q) for q in wn.QUANTITIES + (("relay",) if relay else ())},
                 gain_per_unit_noise={q: [float(x) for x in np.abs(h).sum(axis=0)] for q, h in taps.items()},
                 window_s={q: float(h.shape[0] * dt) for q, h in taps.items()},
                 wall_s=time.perf_counter() - t0)
    return red, stack, facts
