"""How tight are the template-polygon sets? Against an exact set-membership computation.

    python -m studies.tightness [--steps 30] [--structure two_rate|single] [--joint 2]

The reference is written separately from the production code, in NumPy with scipy's
ConvexHull: the exact polygon recursion P_{k+1} = hull(Phi (P_k AND strip_k) + c_k + W_k)
with no template wrapping, W_k drawn as the dense set of bang-bang responses (its
boundary: one switch between the input bounds), so the reference is a slightly *inner*
approximation of the exact set. It uses the same recorded measurements, estimates and
delta_a as one rollout. Reported: area(ours) / area(exact) and the e-widths, per step.
"""
from __future__ import annotations

import json

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from benchmarks.numpy_baseline import clip_polygon, template_vertices  # noqa: E402
from exjax import control as ctl  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402
from exjax.config import TWO_RATE, Config  # noqa: E402
from studies._cli import CliError, Parser, add_out_options, mark_latest, output_dir, positive_int, run_cli  # noqa: E402


def hull_points(points):
    h = ConvexHull(points)
    return points[h.vertices], h.volume  # 2-D: volume is the area


def bang_bang_points(b_s, ts, lo, hi, n_switch=200):
    """Responses int b(s) u(s) ds of single-switch inputs: the boundary of W."""
    q = b_s.shape[0]
    ds = ts / q
    pts = []
    for k in np.linspace(0, q, n_switch + 1).astype(int):
        first = np.arange(q) < k
        for a, b in ((hi, lo), (lo, hi)):
            u = np.where(first, a, b)
            pts.append((u[:, None] * b_s).sum(0) * ds)
    return np.asarray(pts)


def main(argv=None):
    ap = Parser(prog="python -m studies.tightness", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=positive_int, default=30, help="control steps compared")
    ap.add_argument("--structure", choices=("single", "two_rate"), default="two_rate", help="loop structure")
    ap.add_argument("--joint", type=int, choices=(0, 1, 2), default=2, help="joint (0 boom, 1 stick, 2 bucket)")
    ap.add_argument("--n-dirs", type=positive_int, default=32, help="template directions (multiple of 4)")
    add_out_options(ap, "tightness")
    args = ap.parse_args(argv)
    output_dir(args, "tightness", f"{args.structure}-joint{args.joint}-dirs{args.n_dirs}")
    kw = TWO_RATE if args.structure == "two_rate" else {}
    cfg = Config(**{**kw, "n_dirs": args.n_dirs})
    try:
        cfg.validate()
    except ValueError as e:
        raise CliError(str(e)) from None
    model = sim.build_model(cfg)
    spec = sim.spec_of(cfg)
    s = mc.sample_one(model, cfg, jax.random.key(1), 0)
    out = sim.as_arrays(jax.jit(sim.rollout, static_argnums=2)(model, s, spec))
    j, ts = args.joint, cfg.ts
    phi, gam = np.asarray(model.est.phi[j]), np.asarray(model.est.gam[j])
    normals = np.asarray(model.est.normals)
    noise = float(model.ctrl.noise[j])
    b_s = np.asarray(ctl.design_model(cfg.kp, cfg.kv, ts, cfg.structure == "two_rate")[2][j])
    e0, v0 = np.deg2rad(cfg.init_e_deg), np.deg2rad(cfg.init_edot_deg)
    poly = np.array([[-e0, -v0], [e0, -v0], [e0, v0], [-e0, v0]])
    rows = []
    for k in range(args.steps):
        e_meas = out["q_des"][k, j] - out["q_meas"][k, j]
        exact = clip_polygon(poly, e_meas - noise, e_meas + noise)
        exact, area_exact = hull_points(exact)
        ours, area_ours = hull_points(template_vertices(normals, out["set_support"][k, j]))
        rows.append(dict(step=k, area_ratio=area_ours / area_exact,
                         width_e_ours=float(np.ptp(ours[:, 0])), width_e_exact=float(np.ptp(exact[:, 0])),
                         width_edot_ours=float(np.ptp(ours[:, 1])), width_edot_exact=float(np.ptp(exact[:, 1]))))
        x_hat, da = out["x_hat"][k, j], out["delta_a"][k, j]
        if cfg.structure == "two_rate":
            c0 = np.zeros(2)
        else:
            fb = float(model.ctrl.gains.kp[j]) * x_hat[0] + float(model.ctrl.gains.kv[j]) * x_hat[1]
            c0 = -gam * fb + np.asarray(model.ref.d_shift[k, j])
        w = bang_bang_points(b_s, ts, float(model.bounds.eta_lo[k, j]), float(model.bounds.eta_hi[k, j]))
        pred = (exact @ phi.T + c0 - gam * da)[:, None, :] + w[None, :, :]
        poly, _ = hull_points(pred.reshape(-1, 2))
    ratios = np.array([r["area_ratio"] for r in rows])
    summary = dict(structure=args.structure, joint=j, steps=args.steps, n_dirs=int(normals.shape[0]),
                   area_ratio_max=float(ratios.max()), area_ratio_median=float(np.median(ratios)),
                   area_ratio_min=float(ratios.min()),
                   width_e_ratio_max=float(max(r["width_e_ours"] / r["width_e_exact"] for r in rows)),
                   width_edot_ratio_max=float(max(r["width_edot_ours"] / r["width_edot_exact"] for r in rows)),
                   rows=rows)
    (args.out / f"tightness_{args.structure}_joint{j}_dirs{args.n_dirs}.json").write_text(json.dumps(summary, indent=1))
    mark_latest(args.out, "tightness")
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}))
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
