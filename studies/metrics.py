"""The figures a control engineer holds against the paper and the machine: each reading of
the paper's accuracy claims (``paper_metrics``, A50) and the peak torques against the
joint-torque limits (``torque_facts``, A49)."""
from __future__ import annotations

import numpy as np

from studies._cli import JOINTS

CUT_DEPTH_M = 0.34  # the paper's 1.2 cm = 3.5 % implies percentages of the cut depth


def has_torque_limits(cfg) -> bool:
    """Whether the loop saturates the torque (any finite limit; cfg: a Config or its dict)."""
    lim = cfg["torque_limit"] if isinstance(cfg, dict) else cfg.torque_limit
    return bool(np.any(np.isfinite(np.asarray(lim, float))))


PAPER_FIGURES = dict(boom=0.1, stick=0.2, bucket=1.0, digging_cm=1.2, digging_percent=3.5)
"""The paper's claims (section 5): errors below these [deg], the digging error below 1.2 cm or 3.5 %."""

JOINT_METRICS = (("control_steps", "max_e", "at the 0.1 s control steps, whole run (ours until session 10)"),
                 ("plant_rate", "peak_e_sub", "every 1 ms state, whole run"),
                 ("plant_rate_in_cut", "peak_e_cut", "every 1 ms state while the plan's teeth are in the soil"))
DIG_METRICS = (("same_time_control_steps", "max_tip_err",
                "|tip - planned tip at the same time|, 0.1 s steps, whole run"),
               ("same_time_plant_rate", "peak_tip_sub", "the same at every 1 ms state"),
               ("same_time_in_cut", "peak_tip_cut", "the same while the plan's teeth are in the soil"),
               ("normal_to_path_in_cut", "peak_contour_cut", "distance from the planned path, normal to it, "
                                                              "while the plan's teeth are in the soil"))


def paper_metrics(a, sel, cfg):
    """Each reading of the paper's accuracy figures (A50), max and p99 over the finite samples:
    joint errors [deg] and digging errors [cm, and % of the 0.34 m cut depth, which 1.2 cm =
    3.5 % implies]; None for a run saved before the loop recorded them."""
    if "peak_contour_cut" not in a or not sel.any():
        return None

    def st(x, scale):
        return dict(max=float(scale * np.max(x)), p99=float(scale * np.percentile(x, 99)))

    joints = {name: dict(meaning=text, **{j: st(a[key][sel, i], 180 / np.pi) for i, j in enumerate(JOINTS)})
              for name, key, text in JOINT_METRICS}
    dig = {}
    for name, key, text in DIG_METRICS:
        cm = st(a[key][sel], 100.0)
        dig[name] = dict(meaning=text, cm=cm, percent_of_cut={k: v / (100 * CUT_DEPTH_M) * 100 for k, v in cm.items()})
    scale = cfg.init_error_sample_scale
    return dict(joint_error_deg=joints, digging=dig, paper=PAPER_FIGURES, cut_depth_m=CUT_DEPTH_M,
                initial_error=("zero (the paper's Fig. 6 starts at zero error; the estimator still assumes the "
                               "initial set)"
                               if scale == 0 else f"uniform in +- {scale:g} x the initial set "
                                                  f"(+- {cfg.init_e_deg:g} deg, +- {cfg.init_edot_deg:g} deg/s)"))


def torque_facts(a, sel, cfg):
    """Peak torques against the limits: delivered and commanded, and the samples that hit
    a limit (None for a run saved before the loop recorded the command)."""
    if "peak_tau_cmd" not in a:
        return None
    from exjax.config import EXCAVATOR_TORQUE_LIMITS

    enforced = has_torque_limits(cfg)
    lim = np.asarray(cfg.torque_limit if enforced else EXCAVATOR_TORQUE_LIMITS, float)
    cmd = a["peak_tau_cmd"][sel]
    return dict(enforced=enforced, limit_kNm={j: float(lim[i] / 1e3) for i, j in enumerate(JOINTS)},
                peak_delivered_kNm={j: float(a["peak_tau"][sel, i].max() / 1e3) for i, j in enumerate(JOINTS)},
                peak_commanded_kNm={j: float(cmd[:, i].max() / 1e3) for i, j in enumerate(JOINTS)},
                samples_over_limit={j: int((cmd[:, i] > lim[i]).sum()) for i, j in enumerate(JOINTS)},
                samples_over_any_limit=int(np.any(cmd > lim, axis=-1).sum()),
                excess_covered_kNm={j: float(v / 1e3) for j, v in zip(JOINTS, cfg.torque_excess_bound)},
                samples_over_limit_plus_covered={j: int((cmd[:, i] > lim[i] + cfg.torque_excess_bound[i]).sum())
                                                 for i, j in enumerate(JOINTS)} if enforced else None,
                meaning=("limits enforced as saturation; Omega_eta covers a command up to limit + excess_covered "
                         "(|D^-1| times the excess, A49); a sample beyond it breaks the premise" if enforced else
                         "limits not enforced (torque_limit off): the counts say how many samples would have hit "
                         "the reference limits (config.EXCAVATOR_TORQUE_LIMITS)"))
