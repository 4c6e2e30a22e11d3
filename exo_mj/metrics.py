"""Run metrics, from ground truth.

The paper's Table 1 index is the normalised average interaction force

    ‖F_hm‖_nrms = ( (1/T)∫|F_hm|² dt )^½ / ( (1/T)∫|q̇|² dt )^½

normalised because no two human motions have the same speed.  With F_hm in N·m and q̇ in
rad/s it has the unit N·m·s/rad.  Samples are uniform in time, so the integrals are means.
"""

from __future__ import annotations

import math

import numpy as np

from .trajectory import Trajectory


def rms(x: np.ndarray) -> float:
    """Root mean square of uniformly sampled values (NaN for an empty array)."""
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def _nrms_after(traj: Trajectory, t0_s: float) -> float:
    """The paper's index over t ≥ t0_s: without the first second, in which the human starts to
    move (runs start settled, exo_mj.sim.SETTLE_S, so this differs little from the index)."""
    sel = traj["t_s"] >= t0_s
    v = rms(traj["qdot_rad_s"][sel])
    return rms(traj["f_hm"][sel]) / v if sel.any() and v > 0 else math.nan


def run_metrics(
    traj: Trajectory,
    valve_limit: float,
    cavitation_pa: float | None = None,
    q_range_rad: tuple[float, float] | None = None,
) -> dict[str, float]:
    """Table 1 metric, tracking metrics and plausibility fractions of one run.

    Besides the paper's index (normalised by the exoskeleton's rms speed) it reports
    ``f_hm_nrms_human``, normalised by the rms speed of the human's intent, and
    ``qdot_err_rms`` = rms(q̇ − q̇_h): the machine's own velocity ripple inflates rms q̇ and
    so lowers the paper's index without lowering the force.
    """
    f_rms = rms(traj["f_hm"])
    v_rms = rms(traj["qdot_rad_s"])
    t = traj["t_s"]
    qh_dot = np.gradient(traj["qh_rad"], t) if traj.n > 1 else np.zeros(traj.n)
    vh_rms = rms(qh_dot)
    err = traj["q_rad"] - traj["q_ref_rad"]
    err = err[np.isfinite(err)]
    out = {
        "f_hm_rms": f_rms,
        "qdot_rms": v_rms,
        "f_hm_nrms": f_rms / v_rms if v_rms > 0 else math.nan,
        "f_hm_nrms_human": f_rms / vh_rms if vh_rms > 0 else math.nan,
        "f_hm_nrms_from_1s": _nrms_after(traj, 1.0),
        "qdot_err_rms": rms(traj["qdot_rad_s"] - qh_dot),
        "f_hm_max_abs": float(np.max(np.abs(traj["f_hm"]))) if traj.n else math.nan,
        "track_err_rms_rad": rms(err),
        "track_err_max_rad": float(np.max(np.abs(err))) if err.size else math.nan,
        "valve_saturated_fraction": float(np.mean(np.abs(traj["u"]) >= valve_limit)) if traj.n else math.nan,
        "duration_s": float(traj.n and traj["t_s"][-1] - traj["t_s"][0]),
    }
    if cavitation_pa is not None and traj.n:
        floor = cavitation_pa * (1 + 1e-9)
        out["cavitation_fraction"] = float(np.mean((traj["p1_pa"] <= floor) | (traj["p2_pa"] <= floor)))
    if q_range_rad is not None and traj.n:
        lo, hi = q_range_rad
        out["end_stop_fraction"] = float(np.mean((traj["q_rad"] <= lo + 1e-3) | (traj["q_rad"] >= hi - 1e-3)))
    for name in ("theta_hat_1", "theta_hat_2", "theta_hat_e"):
        col = f"ctrl_{name}"
        if col in traj.columns and traj.n:
            out[f"final_{name}"] = float(traj[col][-1])
    return out
