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


def run_metrics(traj: Trajectory, valve_limit: float) -> dict[str, float]:
    """Table 1 metric, tracking metrics and the fraction of time the valve sat at ±valve_limit."""
    f_rms = rms(traj["f_hm"])
    v_rms = rms(traj["qdot_rad_s"])
    err = traj["q_rad"] - traj["q_ref_rad"]
    err = err[np.isfinite(err)]
    out = {
        "f_hm_rms": f_rms,
        "qdot_rms": v_rms,
        "f_hm_nrms": f_rms / v_rms if v_rms > 0 else math.nan,
        "f_hm_max_abs": float(np.max(np.abs(traj["f_hm"]))) if traj.n else math.nan,
        "track_err_rms_rad": rms(err),
        "track_err_max_rad": float(np.max(np.abs(err))) if err.size else math.nan,
        "valve_saturated_fraction": float(np.mean(np.abs(traj["u"]) >= valve_limit)) if traj.n else math.nan,
        "duration_s": float(traj.n and traj["t_s"][-1] - traj["t_s"][0]),
    }
    for name in ("theta_hat_1", "theta_hat_2", "theta_hat_e"):
        col = f"ctrl_{name}"
        if col in traj.columns and traj.n:
            out[f"final_{name}"] = float(traj[col][-1])
    return out
