"""The rig study: the oil column of the data-sheet rig, the loop gains it allows, and Table 1 and
Set1 on the rig variants that the docs compare.  Prints Markdown; ``--json`` also saves the numbers.

    python scripts/rig_study.py [--duration 40] [--json out/rig_study.json]

Variants (plant edits are MJCF numeric overrides, gains are controller fields by name):

* ``default``: the embedded model (data-sheet valve) with the default gains;
* ``paper_gains``: the same rig with the paper's low-level gains (C1 k_loop = kp/VF = 50 1/s,
  C2/C3 k2 = 30 1/s with γ2 = 200 1/s²);
* ``previous_rig``: the rig before the data-sheet valve (flow gains matched to the paper's
  VF = 0.6, 1e-12 m³/(s·Pa) of cross-piston and of null leakage per edge, 60 Hz spool) with the
  paper's gains: the configuration that the earlier Table 1 came from;
* ``seal_friction``: the default with the 25 N PTFE-seal estimate (1.25 N·m at the knee);
* ``paper_gains_fast_valve``: the paper's gains on the rig with a 200 Hz spool.

An oscillation is measured on the joint velocity: its rms in the 5–45 Hz band (zero-phase
Butterworth, scipy.signal) and the frequency of the band's spectral peak (Welch).  The human's
motion is below 1 Hz, so the band holds only the machine's own ripple.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from scipy import signal

from exo_mj import rig
from exo_mj.experiments import TABLE1, build_experiment, configure
from exo_mj.human import Hold
from exo_mj.metrics import run_metrics
from exo_mj.model import load_model
from exo_mj.sim import simulate

PAPER_GAINS = {
    "c1": {"loop_gain_per_s": 50.0},
    "c2": {"k2_per_s": 30.0},
    "c3": {"k2_per_s": 30.0, "gamma2_per_s2": 200.0},
}
PREVIOUS_RIG = {  # the coefficients of the model before the data-sheet valve
    "hyd_flow_gain_1": 1.7359380963850853e-08,
    "hyd_flow_gain_2": 6.248714153442176e-09,
    "hyd_leakage_m3_s_pa": 1.0e-12,
    "hyd_null_leakage_m3_s_pa": 1.0e-12,
    "hyd_spool_bandwidth_rad_s": 377.0,
}
VARIANTS: dict[str, tuple[dict, dict]] = {  # name: (hyd overrides, gains by low-level loop)
    "default": ({}, {}),
    "paper_gains": ({}, PAPER_GAINS),
    "previous_rig": (PREVIOUS_RIG, {"c1": {"kp_per_rad": 30.0, "vf_s_per_rad": 0.6}, **PAPER_GAINS}),
    "seal_friction": ({"knee_coulomb_nm": 1.25}, {}),
    "paper_gains_fast_valve": ({"hyd_spool_bandwidth_rad_s": 2 * math.pi * 200.0}, PAPER_GAINS),
}
RIPPLE_BAND_HZ = (5.0, 45.0)


def ripple(qdot: np.ndarray, t_s: np.ndarray, skip_s: float = 1.0) -> tuple[float, float]:
    """(rms [rad/s], peak frequency [Hz]) of the joint velocity in RIPPLE_BAND_HZ after skip_s."""
    fs = 1.0 / float(t_s[1] - t_s[0])
    sos = signal.butter(4, RIPPLE_BAND_HZ, btype="bandpass", fs=fs, output="sos")
    x = signal.sosfiltfilt(sos, qdot)[t_s >= skip_s]
    f, p = signal.welch(x, fs=fs, nperseg=min(512, x.size))
    return float(np.sqrt(np.mean(x * x))), float(f[np.argmax(p)])


def run(experiment: str, high, low: str, hyd: dict, gains: dict, duration: float, payload=None, hold=False) -> dict:
    cfg = configure(experiment, high=high, low=low, duration_s=duration, payload_kg=payload)
    km, ctrl, human = build_experiment(cfg, hyd_overrides=hyd or None, gains=gains.get(low))
    res = simulate(km, ctrl, Hold(0.4) if hold else human, duration_s=duration, record_poses=False)
    tr = res.trajectory
    m = run_metrics(tr, km.hyd.valve_limit, km.hyd.cavitation_pa, km.q_range_rad)
    m["ripple_rms_rad_s"], m["ripple_peak_hz"] = ripple(tr["qdot_rad_s"], tr["t_s"])
    m["status"] = res.status
    return m


def oil_column_table() -> list[dict]:
    rows = []
    for payload in (None, 1.72):
        km = load_model(payload_kg=payload)
        mech = km.mech
        for label, q, qd in (
            ("null", 0.0, None),
            ("holding", 0.4, 0.0),
            ("+0.15 rad/s", 0.4, 0.15),
            ("−0.15 rad/s", 0.4, -0.15),
        ):
            mode = rig.oil_column_mode(km.hyd, mech.J_kgm2, mech.gravity_nm, mech.damping_nms, q, qd)
            rows.append(
                {
                    "payload_kg": payload or 0.0,
                    "point": label,
                    "q_rad": q,
                    "frequency_rad_s": mode.frequency_rad_s,
                    "damping_ratio": mode.damping_ratio,
                    "routh_limit_per_s": 2.0 * mode.damping_ratio * mode.frequency_rad_s,
                    **{f"by_{k}": v for k, v in mode.damping_by_term.items()},
                }
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=40.0, help="seconds per Table 1 row")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    out: dict = {}

    out["oil_column"] = oil_column_table()
    print("### Oil-column mode (exo_mj.rig.oil_column_mode)\n")
    print(
        "| payload | operating point | ω [rad/s] | ζ | 2ζω [1/s] | ζ from: valve Kc | null leakage | cross-piston | viscous B | Coulomb slope |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in out["oil_column"]:
        print(
            f"| {r['payload_kg']:g} kg | {r['point']} | {r['frequency_rad_s']:.1f} | {r['damping_ratio']:.3f} | "
            f"{r['routh_limit_per_s']:.0f} | {r['by_valve_flow_pressure']:.3f} | {r['by_valve_null_leakage']:.3f} | "
            f"{r['by_cross_piston_leakage']:.3f} | {r['by_viscous_friction']:.3f} | {r['by_coulomb_slope']:.3f} |"
        )

    print("\n### Low-level loop gain against the oil column (Set1, 25 s)\n")
    print(
        "| loop gain [1/s] | C1: rms z2 [rad] | C1: ripple rms [rad/s] @ peak | C3: rms z2 [rad] | C3: ripple rms [rad/s] @ peak |"
    )
    print("|---:|---:|---:|---:|---:|")
    out["gain_sweep"] = []
    for k in (5.0, 10.0, 15.0, 20.0, 30.0, 50.0):
        c1 = run("set1", None, "c1", {}, {"c1": {"loop_gain_per_s": k}}, 25.0)
        c3 = run("set1", None, "c3", {}, {"c3": {"k2_per_s": k, "gamma2_per_s2": (k / 2) ** 2}}, 25.0)
        out["gain_sweep"].append({"gain_per_s": k, "c1": c1, "c3": c3})
        print(
            f"| {k:g} | {c1['track_err_rms_rad']:.2e} | {c1['ripple_rms_rad_s']:.3f} @ {c1['ripple_peak_hz']:.1f} Hz | "
            f"{c3['track_err_rms_rad']:.2e} | {c3['ripple_rms_rad_s']:.3f} @ {c3['ripple_peak_hz']:.1f} Hz |"
        )

    print("\n### Set1 tracking, rms z2 [rad] (ripple rms [rad/s])\n")
    print("| variant | C1 | C2 | C3 |")
    print("|---|---:|---:|---:|")
    out["set1"] = {}
    for name in ("default", "paper_gains", "previous_rig"):
        hyd, gains = VARIANTS[name]
        row = {low: run("set1", None, low, hyd, gains, 25.0) for low in ("c1", "c2", "c3")}
        out["set1"][name] = row
        cells = " | ".join(f"{row[lo]['track_err_rms_rad']:.2e} ({row[lo]['ripple_rms_rad_s']:.3f})" for lo in row)
        print(f"| {name} | {cells} |")

    print(f"\n### Table 1 by variant ({args.duration:g} s per row, seed 0)\n")
    names = list(VARIANTS)
    print("| row | paper / FDRC+C1 | " + " | ".join(f"{n}: nrms (ratio) [ripple, sat]" for n in names) + " |")
    print("|---|---:|" + "---:|" * len(names))
    out["table1"] = {n: {} for n in names}
    for row in TABLE1:
        for n in names:
            hyd, gains = VARIANTS[n]
            out["table1"][n][row.key] = run(row.experiment, row.high, row.low, hyd, gains, args.duration)
    first = TABLE1[0]
    for row in TABLE1:
        cells = []
        for n in names:
            m, base = out["table1"][n][row.key], out["table1"][n][first.key]
            cells.append(
                f"{m['f_hm_nrms']:.3f} ({m['f_hm_nrms'] / base['f_hm_nrms']:.3f}) "
                f"[{m['ripple_rms_rad_s']:.2f}, {100 * m['valve_saturated_fraction']:.0f} %]"
            )
        print(f"| {row.key} | {row.paper_nrms / first.paper_nrms:.3f} | " + " | ".join(cells) + " |")

    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
