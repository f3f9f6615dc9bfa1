"""Where the a-priori tube's width comes from: at each joint's largest |e| bound, its parts.

    python -m studies.tube_budget [--config FILE.toml | --run DIR] [--out FILE.json]

The tube (``exjax.tube``) is, at every 1 ms instant, the smaller of two bounds: the exact
recursion of the two-rate loop driven by the mismatch bound M, the noise and delta_a, and
the design model (8) driven by Omega_eta and delta_a. Each is a sum of one non-negative
term per input, so at the tube's peak the study lists every term, and which bound is the
smaller there, with the l1 gain of each from its input (times Kp). Nothing runs but the
model's build (about 10 s here).

With ``--run DIR`` (a ``studies.worst_case`` output) the model is that run's, and its
a-priori ratio (tube over the worst |e| found) splits exactly into three factors:
    the tube's peak over Omega_eta's largest half-width / Kp  (what the tube's own step adds)
  x Omega_eta's largest half-width over the largest |eta| found (eta_halfwidth_ratio_peak)
  x the largest |eta| found over Kp x the worst |e| found      (how far the realised eta is
                                                                from a sustained worst case).
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys

from studies._cli import JOINTS, CliError, Parser, check_writable, load_config, run_cli

NO_TUBE = ("this configuration has no a-priori tube (it needs structure two_rate, the derived or structured "
           "Omega_eta and a controller with sets)")


def budget(cfg, model) -> dict:
    """{joint: ``tube.split`` row} of a model built from cfg; CliError where it has no tube."""
    from exjax import simulate as sim
    from exjax import tube as tube_mod

    if not sim.tube_defined(cfg):
        raise CliError(NO_TUBE)
    try:
        _, rows = sim.apriori_tube(model, cfg, with_split=True)
    except tube_mod.TubeDiverged as e:
        raise CliError(str(e)) from None
    return dict(zip(JOINTS, rows))


def factors(rows: dict, tightness: dict) -> dict:
    """{joint: the three factors of the a-priori ratio} (module docstring) from a run's
    summary ``tightness``; their product is the ratio itself."""
    from exjax.tube import apriori_factors

    return {j: dict(**apriori_factors(r["tube_e"], r["eta_halfwidth_max"], r["kp"], tightness["apriori_ratio"][j],
                                      tightness["eta_halfwidth_ratio_peak"][j]),
                    apriori_ratio=tightness["apriori_ratio"][j])
            for j, r in rows.items()}


def table(rows: dict, fac: dict | None) -> str:
    deg = math.degrees(1.0)
    lines = ["a-priori tube at each joint's peak [deg]  (boom / stick / bucket)"]
    lines.append("  peak at t [s]: " + " / ".join(f"{rows[j]['t_peak_s']:.3f}" for j in JOINTS))
    lines.append("  tube: " + " / ".join(f"{rows[j]['tube_e'] * deg:.3g}" for j in JOINTS)
                 + "   smaller bound there: " + " / ".join(rows[j]["active"] for j in JOINTS))
    for kind, title in (("design", "design model (8), driven by Omega_eta"),
                        ("recursion", "exact recursion, driven by M")):
        lines.append(f"  {title}: total " + " / ".join(f"{rows[j][kind + '_total'] * deg:.3g}" for j in JOINTS))
        for part in rows[JOINTS[0]][kind]:
            lines.append(f"    {part}: " + " / ".join(f"{rows[j][kind][part] * deg:.3g}" for j in JOINTS))
    lines.append("  Omega_eta half-width there [rad/s^2]: "
                 + " / ".join(f"{rows[j]['eta_halfwidth']:.4g}" for j in JOINTS)
                 + ";  M there: " + " / ".join(f"{rows[j]['m_bound']:.4g}" for j in JOINTS))
    lines.append("  l1 gain x Kp, eta -> e (design model): "
                 + " / ".join(f"{rows[j]['gain_eta_to_e_x_kp']:.4f}" for j in JOINTS)
                 + ";  m -> e (recursion): " + " / ".join(f"{rows[j]['gain_m_to_e_x_kp']:.3f}" for j in JOINTS))
    if fac:
        lines.append("a-priori ratio = tube step x Omega_eta's peak ratio x realised |eta| over Kp |e|:")
        for j in JOINTS:
            f = fac[j]
            lines.append(f"  {j}: {f['apriori_ratio']:.3g} = {f['tube_step']:.4f} x {f['eta_halfwidth_ratio_peak']:.3g}"
                         f" x {f['realised_eta_over_kp_e']:.3g}")
    return "\n".join(lines)


def main(argv=None):
    ap = Parser(prog="python -m studies.tube_budget", description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--config", type=pathlib.Path, default=None,
                     help="a TOML configuration (default: the two-rate default)")
    src.add_argument("--run", type=pathlib.Path, default=None,
                     help="a studies.worst_case output folder: its configuration, "
                          "and its a-priori ratio split into factors")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="write the budget as JSON here")
    args = ap.parse_args(argv)
    check_writable(args.out)
    summary = None
    if args.run is not None:
        f = args.run / "summary.json"
        if not f.is_file():
            raise CliError(f"{args.run}: no summary.json (not a worst_case output folder)")
        try:
            summary = json.loads(f.read_text())
            d, t = summary["config"], summary["tightness"]
            if not isinstance(d, dict):
                raise TypeError("its config is not a table")
            for key in ("apriori_ratio", "eta_halfwidth_ratio_peak"):
                if not all(isinstance(t[key][j], (int, float)) for j in JOINTS):
                    raise TypeError(f"tightness.{key} is not a number for every joint (a run with no tube?)")
            float(summary["tracking_bound_apriori_deg"]["bucket"])
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as e:
            raise CliError(f"{f}: not a worst_case summary with an a-priori ratio ({e})") from None
        from exjax.config import from_dict

        try:
            cfg = from_dict(d)
        except (ValueError, TypeError) as e:
            raise CliError(f"{f}: its configuration does not load ({e})") from None
    else:
        from exjax.config import TWO_RATE

        cfg = load_config(args.config, base=None if args.config else TWO_RATE)
    import jax

    jax.config.update("jax_enable_x64", True)
    from exjax import simulate as sim

    if not sim.tube_defined(cfg):  # before the build, not after
        raise CliError(NO_TUBE)
    print("[tube_budget] building the model", file=sys.stderr, flush=True)
    model = sim.build_model(cfg)
    rows = budget(cfg, model)
    for j, r in zip(JOINTS, rows.values()):
        r["kp"] = float(model.ctrl.gains.kp[JOINTS.index(j)])
    fac = None
    if summary is not None:  # the factors need this code's tube to be the run's
        saved = [summary["tracking_bound_apriori_deg"][j] for j in JOINTS]
        built = [math.degrees(rows[j]["tube_e"]) for j in JOINTS]
        if any(abs(a - b) > 1e-6 * abs(a) for a, b in zip(saved, built)):
            raise CliError(f"{args.run}: this code's a-priori tube "
                           f"({' / '.join(f'{b:.4g}' for b in built)} deg) is not "
                           f"the run's ({' / '.join(f'{a:.4g}' for a in saved)}): the run was made with other code")
        fac = factors(rows, summary["tightness"])
    print(table(rows, fac))
    if args.out is not None:
        args.out.write_text(json.dumps(dict(config=dataclasses.asdict(cfg),
                                            run=None if args.run is None else str(args.run),
                                            units="rad, rad/s^2", peaks=rows, factors=fac), indent=1, default=str))
    return 0


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
