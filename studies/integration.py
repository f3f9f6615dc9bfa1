"""The integration check of a worst-case run (A47): its worst samples re-run with the plant
at a tenth of its integrator step, and the headline figures compared."""
from __future__ import annotations


def integration_check(arrays, fine_fn, k, spec, rel_tol=0.01, abs_tol_deg=0.01):
    """The K worst finite samples of each joint's peak |e| at the plant's rate and of the
    digging error, re-run by ``fine_fn`` (RK4 at a tenth of the step): per figure, the run's
    maximum against the maximum of the same samples at the fine step. ``converged`` when
    every one agrees within max(rel_tol x value, abs_tol) (1 cm for the digging error).
    It can miss a sample that only the fine step puts on top (it re-runs the run's top K)."""
    import numpy as np

    from studies.summary import JOINTS

    ok = arrays["finite"].astype(bool)
    figs = {j: np.rad2deg(arrays["peak_e_sub"][:, i]) for i, j in enumerate(JOINTS)}
    figs["digging_cm"] = 100 * arrays["peak_tip_sub"]
    picks = {name: [int(i) for i in np.argsort(-np.where(ok, v, -np.inf))[:k] if ok[i]] for name, v in figs.items()}
    idx = sorted({i for p in picks.values() for i in p})
    step_ms = 1e3 * spec.ts / spec.n_sub / spec.plant_steps  # the run's integrator step
    out = dict(reference=f"RK4 at {step_ms / 10:g} ms", plant=f"{spec.integrator.value} x "
               f"{spec.plant_steps} per {1e3 * spec.ts / spec.n_sub:g} ms substep", samples_per_figure=k, figures={})
    if not idx:
        return dict(out, converged=False, remark="integration check: no finite sample to re-run")
    pad = np.array(idx + [idx[-1]] * (4 * k - len(idx)))
    red = {key: np.asarray(v)[: len(idx)] for key, v in fine_fn(pad).items()}
    pos = {i: n for n, i in enumerate(idx)}
    fine = {j: np.rad2deg(red["peak_e_sub"][:, i]) for i, j in enumerate(JOINTS)}
    fine["digging_cm"] = 100 * red["peak_tip_sub"]
    bad = []
    for name, p in picks.items():
        if not p:
            continue
        run_v = [float(figs[name][i]) for i in p]
        fine_v = [float(fine[name][pos[i]]) for i in p]
        tol = max(rel_tol * max(run_v), 1.0 if name == "digging_cm" else abs_tol_deg)
        # a fine re-run that fails (NaN) disagrees: the comparison below is False for NaN
        agree = bool(np.all(np.isfinite(fine_v)) and abs(np.max(run_v) - np.max(fine_v)) <= tol)
        out["figures"][name] = dict(samples=p, run=run_v, fine=fine_v, run_max=max(run_v),
                                    fine_max=float(np.max(fine_v)),
                                    max_abs_dev=float(np.max(np.abs(np.subtract(run_v, fine_v)))), tol=tol, agree=agree)
        if not agree:
            unit = "cm" if name == "digging_cm" else "deg"
            bad.append(f"{name.removesuffix('_cm')} peak {max(run_v):.3g} {unit} at the run's step, "
                       f"{np.max(fine_v):.3g} {unit} at a tenth of it (its worst samples re-run)")
    out["converged"] = not bad
    out["remark"] = ("integration check: the worst samples' maxima agree at a tenth of the step" if not bad else
                     "integration check FAILED, the plant's step changes the headline: " + ", ".join(bad))
    return out
