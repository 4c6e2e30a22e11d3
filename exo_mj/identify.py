"""``exo-mj identify``: the paper's off-line estimation of θ̂(0) on the simulated rig.

The rig is excited with the human detached (interface stiffness 0) under the position loop of
:mod:`exo_mj.excitation`; the fit then uses only what hardware delivers — the quantised encoder
angle, the noisy pressure transducers and the valve command u — never the simulator's state.

Mechanical row (Eq. 1/2 with T_hm = 0):

    τ_cyl = −h·(A1·P1 − A2·P2) = J·q̈ + m·g·l_c·sin q + B·q̇ + A·S(q̇),   S = (2/π)·atan(900·q̇)

τ_cyl comes from the measured pressures and the known geometry.  Every signal passes through
the same zero-phase low-pass L (Butterworth, scipy.signal.sosfiltfilt): q̇ and q̈ are central
differences (np.gradient) of L[q], which equal L applied to the derivatives because L is
linear and time-invariant, and the other regressors are L[sin q], L[S(q̇)]; the left side is
L[τ_cyl].  Filtering both sides identically keeps the filter's lag out of the estimates.
[J, m·g·l_c, B, A] follow from scipy.linalg.lstsq.  At the paper's 10 ms sample time the
estimate of J carries a small sampled-data bias, downwards: the valve command is held
between samples, so within a sample the pressures follow the oil-column response to each
new command, which central differences of sampled angles cannot see.  The bias grows with
ω_h·ts and vanishes at a few-millisecond sample time; βe below carries the same kind.

Pressure rows (βe).  Eq. 1 per chamber, over one sample interval k (u_k held):

    V1/βe·Ṗ1 =  A1·h·q̇ + Q1 − Cl·(P1 − P2) + Cn·(Ps + Pr − 2·P1)
    V2/βe·Ṗ2 = −A2·h·q̇ − Q2 + Cl·(P1 − P2) + Cn·(Ps + Pr − 2·P2)

The valve flows Q1, Q2 come from the model's valve (hydraulics.valve_flows_kernel, its flow
gains and laminar region) at the interval's mean spool position, with the spool *included*
as the first-order lag of the model's bandwidth driven by the held u (exact interval mean).
Adding A2×(row 1) and A1×(row 2) eliminates q̇:

    (A2·V1·Ṗ1 + A1·V2·Ṗ2) = βe·(A2·Q1 − A1·Q2) + βe·Cl·(A1 − A2)·(P1 − P2)
                             + βe·Cn·(A2·(S − 2P1) + A1·(S − 2P2))

which is linear in (βe, βe·Cl, βe·Cn).  The encoder velocity is left out on purpose: the
piston flow A·h·q̇ and the valve flow nearly cancel, the oil's compression is the small
difference, and the encoder's quantisation noise in q̇ would then sit in the regressor and
attenuate βe (errors in variables).  Ṗ is the forward difference over the interval, so it
matches the interval-mean flows; both sides are filtered with L.

The paper's own model has neither leakage nor spool dynamics.  Its βe row (Eq. 2, the
A1·ẋ4 − A2·ẋ5 row with the constant θ9) is fitted as well and reported under
``bulk_modulus_variants``.  Near null, where an excitation spends much of its time, even a
servo valve's null leakage carries a flow comparable to the compression flow V/βe·Ṗ.  In the
leak-free model that flow remains in the regressor
(valve flow plus piston flow no longer balance), where they vary with the load pressure but
not with Ṗ; least squares then shrinks θ8 towards zero (omitted-variable bias), and the
constant θ9 cannot absorb a pressure-dependent flow.  The paper's βe is therefore not
identifiable with its own model on a plant that leaks at all: it comes out far too low, of
either sign.  The variant with leakage but without the spool lag shows what neglecting the valve
dynamics alone costs (also downwards: the spool lag looks like extra compliance).

95 % intervals: moving-block bootstrap of the regression rows (pairs of left side and
regressors), with numpy's Generator seeded from the run's seed, percentile intervals.  The
rows are strongly autocorrelated (the low-pass alone correlates neighbouring rows over about
fs/fc samples, and model errors such as the sampled-data effect add slower correlation), so
σ²·(AᵀA)⁻¹ would be far too narrow.  Resampling whole blocks keeps the joint correlation of
residuals and regressors inside a block without assuming a residual spectrum, which a
Newey–West or effective-sample-size correction would need.  The block length is twice the
lag at which the residual autocorrelation first falls below 0.1, and at least the filter's
memory.  The intervals cover noise, not the deterministic biases named above.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from scipy import signal

from . import signals
from .argtypes import nonneg_int as _arg_seed
from .argtypes import pos_float as _arg_seconds
from .excitation import EXCITATIONS, ExcitationSpec, PositionLoop, valve_speed_gain_rad_s
from .hydraulics import param_vector, valve_flows_kernel
from .model import KneeExoModel, load_model
from .params import HYD_RANGES, ParameterError, Range, SensorParams

SCHEMA = "exo_mj.nominal/1"
DEFAULT_DURATION_S = 20.0
FILTER_CUTOFF_HZ = 4.0  #: L: above the chirp's 2.5 Hz, well below the 15 Hz oil-column mode
FILTER_ORDER = 4
JOINT_MARGIN_RAD = 0.1  #: the excitation stays this far inside the end stops
BOOTSTRAP_RESAMPLES = 400
_TWO_OVER_PI = 2.0 / math.pi

#: nominal.json estimate keys, their units and their admissible ranges (load_nominal).
NOMINAL_KEYS: dict[str, tuple[str, Range]] = {
    "J_kgm2": ("kg*m^2", Range(1e-4, 1e3)),
    "gravity_nm": ("N*m", Range(0.0, 1e4)),
    "damping_nms": ("N*m*s/rad", Range(0.0, 1e4)),
    "coulomb_nm": ("N*m", Range(0.0, 1e4)),
    "bulk_modulus_pa": ("Pa", HYD_RANGES["bulk_modulus_pa"]),
}


class IdentificationError(RuntimeError):
    """The excitation run failed (left the joint range, diverged) or gave no usable data."""


@dataclass(frozen=True)
class Fit:
    """One least-squares fit: estimates, bootstrap intervals and the residual."""

    names: tuple[str, ...]
    theta: np.ndarray
    ci95: np.ndarray  #: (n, 2) percentile bounds
    draws: np.ndarray  #: (BOOTSTRAP_RESAMPLES, n) bootstrap estimates
    residual_rms: float
    block_len: int

    def get(self, name: str) -> tuple[float, list[float]]:
        i = self.names.index(name)
        return float(self.theta[i]), [float(self.ci95[i, 0]), float(self.ci95[i, 1])]


def lowpass(sample_time_s: float, cutoff_hz: float = FILTER_CUTOFF_HZ):
    """L: zero-phase Butterworth low-pass, applied as ``L(x)`` (scipy.signal.sosfiltfilt)."""
    sos = signal.butter(FILTER_ORDER, cutoff_hz, fs=1.0 / sample_time_s, output="sos")
    return lambda x: signal.sosfiltfilt(sos, np.asarray(x, dtype=float))


def _block_length(residual: np.ndarray, min_len: int) -> int:
    r = residual - residual.mean()
    acf = signal.correlate(r, r, mode="full", method="fft")[r.size - 1 :]
    acf = acf / acf[0] if acf[0] > 0 else acf
    below = np.flatnonzero(np.abs(acf) < 0.1)
    lag = int(below[0]) if below.size else r.size
    return int(min(max(2 * lag, min_len), max(1, r.size // 10)))


def fit_lstsq(y: np.ndarray, x: np.ndarray, names: tuple[str, ...], *, rng: np.random.Generator, min_block: int) -> Fit:
    """Least squares y ≈ x·θ with moving-block-bootstrap 95 % intervals (module docstring)."""
    theta = scipy.linalg.lstsq(x, y)[0]
    res = y - x @ theta
    n = y.size
    b = _block_length(res, min_block)
    n_blocks = -(-n // b)
    draws = np.empty((BOOTSTRAP_RESAMPLES, theta.size))
    for i in range(BOOTSTRAP_RESAMPLES):
        starts = rng.integers(0, n - b + 1, n_blocks)
        idx = (starts[:, None] + np.arange(b)).ravel()[:n]
        draws[i] = scipy.linalg.lstsq(x[idx], y[idx])[0]
    ci = np.percentile(draws, [2.5, 97.5], axis=0).T
    return Fit(names, theta, ci, draws, float(np.sqrt(np.mean(res**2))), b)


def mechanical_fit(traj: dict[str, np.ndarray], km: KneeExoModel, ts: float, keep: slice, rng) -> Fit:
    """[J, m·g·l_c, B, A] from the encoder and the pressure transducers (module docstring)."""
    L = lowpass(ts)
    hp = km.hyd
    q = traj["meas_q_rad"]
    tau = -hp.moment_arm_m * (hp.area_1_m2 * traj["meas_p1_pa"] - hp.area_2_m2 * traj["meas_p2_pa"])
    qf = L(q)
    qd = np.gradient(qf, ts)
    qdd = np.gradient(qd, ts)
    s = _TWO_OVER_PI * np.arctan(hp.coulomb_slope_s_rad * qd)
    x = np.column_stack([qdd, L(np.sin(q)), qd, L(s)])[keep]
    y = L(tau)[keep]
    return fit_lstsq(y, x, ("J", "mgl", "B", "A"), rng=rng, min_block=int(round(1.0 / (FILTER_CUTOFF_HZ * ts))))


def spool_means(u: np.ndarray, ts: float, bandwidth_rad_s: float) -> np.ndarray:
    """Mean spool position over each sample interval, ẋv = ω(u − xv) with u held, xv(0) = 0."""
    if bandwidth_rad_s <= 0.0:
        return np.asarray(u, dtype=float).copy()
    a = math.exp(-ts * bandwidth_rad_s)
    frac = (1.0 - a) / (ts * bandwidth_rad_s)
    out = np.empty(len(u))
    xv = 0.0
    for k, uk in enumerate(np.asarray(u, dtype=float).tolist()):
        out[k] = uk + (xv - uk) * frac
        xv = uk + (xv - uk) * a
    return out


def pressure_fits(traj: dict[str, np.ndarray], km: KneeExoModel, ts: float, keep: slice, rng) -> dict[str, Fit]:
    """βe fits (module docstring): "leaky" (the estimate), "leaky_no_spool", "paper_eq2"."""
    L = lowpass(ts)
    hp = km.hyd
    prm = param_vector(hp)
    a1, a2, h = hp.area_1_m2, hp.area_2_m2, hp.moment_arm_m
    s = hp.supply_pressure_pa + hp.return_pressure_pa
    q, p1, p2 = traj["meas_q_rad"], traj["meas_p1_pa"], traj["meas_p2_pa"]
    u = np.clip(traj["u"], -hp.valve_limit, hp.valve_limit)

    def mid(x: np.ndarray) -> np.ndarray:  # interval mean of a sampled signal
        return 0.5 * (x[1:] + x[:-1])

    pm1, pm2, qm = mid(p1), mid(p2), mid(q)
    v1, v2 = hp.volume_1_m3 - a1 * h * qm, hp.volume_2_m3 + a2 * h * qm
    dp1, dp2 = np.diff(p1) / ts, np.diff(p2) / ts
    piston = h * np.diff(q) / ts  # h·q̇ over the interval
    keep_iv = slice(keep.start, min(keep.stop, len(u) - 1))

    def flows(xv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qq = np.array([valve_flows_kernel(x, a, b, prm)[:2] for x, a, b in zip(xv.tolist(), pm1, pm2)])
        return qq[:, 0], qq[:, 1]

    min_block = int(round(1.0 / (FILTER_CUTOFF_HZ * ts)))
    out: dict[str, Fit] = {}
    y = L(a2 * v1 * dp1 + a1 * v2 * dp2)[keep_iv]
    leak = L((a1 - a2) * (pm1 - pm2))
    null = L(a2 * (s - 2.0 * pm1) + a1 * (s - 2.0 * pm2))
    names = ("beta_e", "beta_e*Cl", "beta_e*Cn")
    for label, xv in (("leaky", spool_means(u[:-1], ts, hp.spool_bandwidth_rad_s)), ("leaky_no_spool", u[:-1])):
        q1, q2 = flows(xv)
        x = np.column_stack([L(a2 * q1 - a1 * q2), leak, null])[keep_iv]
        out[label] = fit_lstsq(y, x, names, rng=rng, min_block=min_block)
    # The paper's Eq. 2 row: A1·Ṗ1 − A2·Ṗ2 = θ8·(Q1·A1/V1 + Q2·A2/V2 + (A1²/V1 + A2²/V2)·h·q̇) + θ9, x_v = u.
    q1, q2 = flows(u[:-1])
    xe = a1 / v1 * (q1 + a1 * piston) + a2 / v2 * (q2 + a2 * piston)
    ye = L(a1 * dp1 - a2 * dp2)[keep_iv]
    xe_rows = np.column_stack([L(xe), np.ones_like(xe)])[keep_iv]
    out["paper_eq2"] = fit_lstsq(ye, xe_rows, ("beta_e", "theta9"), rng=rng, min_block=min_block)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``exo-mj identify`` (bad values: argparse's one-line error, exit 2)."""
    parser.add_argument("--model", type=Path, default=None, help="MJCF file (default: the embedded model)")
    parser.add_argument("--payload-kg", type=float, default=None, help="payload mass [kg] (default: the model's)")
    parser.add_argument("--excitation", choices=EXCITATIONS, default="chirp", help="reference (default chirp)")
    parser.add_argument(
        "--duration",
        type=_arg_seconds,
        default=DEFAULT_DURATION_S,
        help=f"excitation length [s] (default {DEFAULT_DURATION_S:g})",
    )
    parser.add_argument("--seed", type=_arg_seed, default=0, help="seed of sensor noise, prbs/steps and bootstrap")
    parser.add_argument("--no-rrd", action="store_true", help="no Rerun recording of the excitation run")
    parser.add_argument("--out", type=Path, required=True, help="output directory (nominal.json, excitation/)")


def main(args: argparse.Namespace) -> int:
    """Run the sub-command from parsed ``args``; print a summary; return the exit code.

    ParameterError/ModelError/OutputError propagate (the CLI reports them with exit 2); a
    failed excitation prints one line and returns 1 after its partial outputs were written.
    """
    import sys

    try:
        nominal = run_identify(
            args.out,
            model_path=args.model,
            payload_kg=args.payload_kg,
            excitation=args.excitation,
            duration_s=args.duration,
            seed=args.seed,
            rrd=not args.no_rrd,
        )
    except IdentificationError as exc:
        print(f"exo-mj: failed: {' '.join(str(exc).split())} (partial outputs written)", file=sys.stderr)
        return 1
    with signals.deferred():  # nominal.json is written: a late stop request does not unmake the result
        print(summary_table(nominal))
    return 0


def summary_table(nominal: dict[str, Any]) -> str:
    """A small Markdown table of estimate, 95 % interval and truth."""
    lines = ["| quantity | estimate | 95 % interval | truth |", "|---|---|---|---|"]
    for key, (unit, _) in NOMINAL_KEYS.items():
        e = nominal["estimates"][key]
        lines.append(
            f"| {key} [{unit}] | {e['value']:.4g} | [{e['ci95'][0]:.4g}, {e['ci95'][1]:.4g}] | {e['truth']:.4g} |"
        )
    return "\n".join(lines)


def run_identify(
    out_dir: str | Path,
    *,
    model_path: str | Path | None = None,
    payload_kg: float | None = None,
    excitation: str = "chirp",
    duration_s: float = DEFAULT_DURATION_S,
    seed: int = 0,
    sensors: SensorParams = SensorParams(),
    rrd: bool = True,
) -> dict[str, Any]:
    """Excite, record, fit; write DIR/excitation/{result.json, timeseries.csv, run.rrd} and
    DIR/nominal.json; return nominal.json's payload.

    Raises ParameterError for bad arguments (before simulating) and IdentificationError after
    the partial outputs of a failed excitation are written.
    """
    from .human import Hold
    from .record import write_result_json
    from .runner import RerunSink, RunOutputs, check_out_dir, write_outputs
    from .sim import simulate

    spec = ExcitationSpec(kind=excitation, duration_s=duration_s, seed=seed)
    out = check_out_dir(out_dir)  # created below, once every input is checked
    exc_dir = out / "excitation"
    sink = RerunSink(enabled=rrd)
    sink.check(exc_dir)
    km = load_model(model_path, payload_kg=payload_kg, interface_stiffness_nm_rad=0.0)
    ts = sensors.sample_time_s
    lo, hi = km.q_range_rad
    safe = (lo + JOINT_MARGIN_RAD, hi - JOINT_MARGIN_RAD)
    t = np.arange(int(round(duration_s / ts)) + 1) * ts
    q_ref, qd_ref = spec.reference(t)
    if q_ref.min() < safe[0] or q_ref.max() > safe[1]:
        raise ParameterError(
            f"the {excitation} reference spans [{q_ref.min():.3g}, {q_ref.max():.3g}] rad, outside the "
            f"allowed band [{safe[0]:.3g}, {safe[1]:.3g}] rad of this model's knee range"
        )
    loop = PositionLoop(
        q_ref,
        qd_ref,
        sample_time_s=ts,
        speed_gain_rad_s=valve_speed_gain_rad_s(km.hyd),
        valve_limit=km.hyd.valve_limit,
        q_safe_rad=safe,
    )
    q0 = float(q_ref[0])
    config = {"excitation": spec.describe(), "sensors": sensors.__dict__.copy(), "q0_rad": q0}
    with RunOutputs(exc_dir, sink, "identify", config) as outs:  # lock, older files out, "running"
        (out / "nominal.json").unlink(missing_ok=True)  # an older identification's: never beside this one's data
        res = simulate(km, loop, Hold(q0), duration_s=duration_s, sensors=sensors, seed=seed, q0_rad=q0, settle_s=0.0)
        result = write_outputs(
            command="identify",
            config=config,
            km=km,
            controller_config=loop.config_dict(),
            res=res,
            out_dir=exc_dir,
            sink=sink,
            recording_name=f"identify {excitation}",
            outputs=outs,
        )
    if res.status == "interrupted":
        raise KeyboardInterrupt
    if result["status"] != "completed":
        raise IdentificationError(f"excitation run {result['status']}: {result['message']}")

    traj = res.trajectory.columns
    n = traj["t_s"].size
    edge = int(round(spec.fade_s / ts))  # start transient, fades and filter edges
    keep = slice(edge, n - edge)
    if keep.stop - keep.start < 20 * int(round(1.0 / (FILTER_CUTOFF_HZ * ts))):
        raise IdentificationError(f"only {max(0, keep.stop - keep.start)} usable samples; use a longer --duration")
    rng = np.random.default_rng(seed)
    mech = mechanical_fit(traj, km, ts, keep, rng)
    press = pressure_fits(traj, km, ts, keep, rng)
    nominal = _nominal_payload(km, spec, sensors, mech, press, result)
    with signals.deferred():  # a stop request now waits: the identification is done
        write_result_json(out / "nominal.json", nominal)
    return nominal


def _entry(value: float, ci: list[float], truth: float) -> dict[str, Any]:
    return {"value": value, "ci95": ci, "truth": truth}


def _ratio_entry(fit: Fit, name: str, truth: float) -> dict[str, Any]:
    """A conductance C from the fitted product βe·C and βe, its interval from the bootstrap ratios."""
    i, j = fit.names.index(name), fit.names.index("beta_e")
    lo, hi = np.percentile(fit.draws[:, i] / fit.draws[:, j], [2.5, 97.5])
    return _entry(float(fit.theta[i] / fit.theta[j]), [float(lo), float(hi)], truth)


def _nominal_payload(km, spec, sensors, mech: Fit, press: dict[str, Fit], result) -> dict[str, Any]:
    m = km.mech
    leaky = press["leaky"]
    est = {
        "J_kgm2": _entry(*mech.get("J"), m.J_kgm2),
        "gravity_nm": _entry(*mech.get("mgl"), m.gravity_nm),
        "damping_nms": _entry(*mech.get("B"), m.damping_nms),
        "coulomb_nm": _entry(*mech.get("A"), m.coulomb_nm),
        "bulk_modulus_pa": _entry(*leaky.get("beta_e"), km.hyd.bulk_modulus_pa),
        "leakage_m3_s_pa": _ratio_entry(leaky, "beta_e*Cl", km.hyd.leakage_m3_s_pa),
        "null_leakage_m3_s_pa": _ratio_entry(leaky, "beta_e*Cn", km.hyd.null_leakage_m3_s_pa),
    }
    variants = {
        "leakage_and_spool": {
            **est["bulk_modulus_pa"],
            "model": "chamber rows without q_dot, cross-piston and null leakage fitted, spool lag included",
        },
        "leakage_spool_neglected": {
            **_entry(*press["leaky_no_spool"].get("beta_e"), km.hyd.bulk_modulus_pa),
            "model": "as leakage_and_spool but x_v = u",
        },
        "paper_eq2": {
            **_entry(*press["paper_eq2"].get("beta_e"), km.hyd.bulk_modulus_pa),
            "theta9_pa_m2_s": press["paper_eq2"].get("theta9")[0],
            "model": "the paper's Eq. 2 row A1*P1dot - A2*P2dot with constant theta9, no leakage, x_v = u",
        },
    }
    return {
        "schema": SCHEMA,
        "estimates": est,
        "bulk_modulus_variants": variants,
        "residual": {
            "mechanical_rms": {"value": mech.residual_rms, "unit": "N*m"},
            "pressure_rms": {"value": leaky.residual_rms, "unit": "m^5*Pa/s (A2*V1*P1dot + A1*V2*P2dot)"},
            "paper_eq2_rms": {"value": press["paper_eq2"].residual_rms, "unit": "Pa*m^2/s (A1*P1dot - A2*P2dot)"},
            "bootstrap_block_samples": {"mechanical": mech.block_len, "pressure": leaky.block_len},
        },
        "excitation": {
            **spec.describe(),
            "status": result["status"],
            "filter": {"kind": "butterworth_zero_phase", "order": FILTER_ORDER, "cutoff_hz": FILTER_CUTOFF_HZ},
            "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
            "result": str(Path(result["outputs"]["timeseries"]).parent / "result.json"),
            "timeseries": result["outputs"]["timeseries"],
            "rerun": result["outputs"]["rerun"],
        },
        "model": {"path": str(km.path), "sha256": km.sha256, "edits": km.edits},
        "sensors": sensors.__dict__.copy(),
    }


def load_nominal(path: str | Path) -> tuple[dict[str, float], dict[str, str]]:
    """Read and check a nominal.json; return (NominalModel overrides, {"path", "sha256"}).

    Overrides: inv_inertia_1_kg_m2 = 1/J, gravity_1_s2 = m·g·l_c/J, damping_1_s = B/J,
    coulomb_1_s2 = A/J, bulk_modulus_pa = βe.  Any problem raises a one-line ParameterError.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ParameterError(f"nominal file not found: {p}") from None
    except OSError as exc:
        raise ParameterError(f"cannot read nominal file {p}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ParameterError(f"nominal file {p} is not JSON: {' '.join(str(exc).split())}") from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise ParameterError(f"nominal file {p} has schema {got!r}; expected {SCHEMA!r}")
    est = doc.get("estimates")
    if not isinstance(est, dict):
        raise ParameterError(f"nominal file {p} has no 'estimates' object")
    values: dict[str, float] = {}
    for key, (unit, rng) in NOMINAL_KEYS.items():
        entry = est.get(key)
        value = entry.get("value") if isinstance(entry, dict) else None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"nominal file {p} lacks a numeric estimates.{key}.value [{unit}]")
        if not rng.contains(float(value)):
            raise ParameterError(
                f"nominal file {p}: estimates.{key}.value = {value!r} {unit} is non-physical; "
                f"valid range is {rng.describe()}"
            )
        values[key] = float(value)
    j = values["J_kgm2"]
    overrides = {
        "inv_inertia_1_kg_m2": 1.0 / j,
        "gravity_1_s2": values["gravity_nm"] / j,
        "damping_1_s": values["damping_nms"] / j,
        "coulomb_1_s2": values["coulomb_nm"] / j,
        "bulk_modulus_pa": values["bulk_modulus_pa"],
    }
    return overrides, {"path": str(p.resolve()), "sha256": hashlib.sha256(raw).hexdigest()}
