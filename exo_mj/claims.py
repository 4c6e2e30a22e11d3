"""The paper's claims under uncertainty: each claim as a predicate over plausible plants and humans.

A study draws ``runs`` samples by Latin hypercube (:class:`scipy.stats.qmc.LatinHypercube`)
over the range of every quantity the paper does not give (:data:`PARAMETERS`; each range and
its reason is in docs/claims.md).  A sample is one plant and one human: the model's hydraulic
numerics, interface spring, friction and the impedance human's limb and muscle are edited
for it, the human moves by a seeded smooth random motion of the sampled speed and band, and
the sensors get the sampled noise and command delay.  Every controller run of :data:`RUNS`
sees that same plant, human and noise (paired).

Each claim is a *margin* m computed from the sample's runs; the claim holds where m > 0::

    set1_ranking        m = min(ln(e_C1/e_C2), ln(e_C2/e_C3))             e: Set1 rms tracking error
    set1_arc_drc_vs_pid m = ln(e_C1 / max(e_C2, e_C3)) − ln 2              "much better": ≥ 2× smaller
    farc_vs_fdrc        m = ln(n_FDRC+C1 / n_FARC+C1)                      n: the paper's index, Set2
    set3_c3_lowest      m = ln(min(n_C1, n_C2) / n_C3)                     FARC, Set3
    set4_c3_lowest      m = ln(min(n_C1, n_C2) / n_C3)                     FARC, Set4 (1.72 kg)
    set4_near_set3      m = ln 1.1 − |ln(n_C3,Set4 / n_C3,Set3)|           within 10 %
    loops_similar       m = ln 1.15 − max over Set3, Set4 of ln(max n / min n)   within 15 %

A run is *flagged* when, after its first second (the start transient), its valve saturates
more than :data:`SATURATION_FLAG` of the time or
the rms of its valve command above :data:`HF_CUTOFF_HZ` (zero-phase Butterworth high-pass,
after the first second) exceeds :data:`HF_FLAG` of full scale: the human moves below ~1 Hz,
so a large command content above 5 Hz is the loops oscillating (a limit cycle), and the
paper's index rewards oscillation (it divides by the rms speed).  A sample whose runs for a claim include a flagged one is counted in that claim's
``n_flagged`` and left out of its fraction; failed runs likewise (``n_failed``).

Per claim: the fraction of unflagged samples where it holds, its 95 % Wilson interval, and the
three sampled parameters whose Spearman rank correlation with the margin is largest in size.

Execution: one job per (sample, run) through :func:`exo_mj.parallel.run_jobs` on a local
process pool or Dask.  Every finished job is appended as one JSON line to DIR/runs.jsonl
(one ``os.write`` and fsync), so a killed study resumes with only the missing jobs; the design
(DIR/design.json) must match the options of a resumed study.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .files import atomic_write_text, to_json_types
from .params import MAX_DURATION_S, ParameterError, SensorParams

DESIGN_JSON = "design.json"
RUNS_JSONL = "runs.jsonl"
SCHEMA = "exo_mj.claims/1"

#: A run is flagged above this fraction of samples with the valve at its limit.
SATURATION_FLAG = 0.05
#: A run is flagged when the rms of its valve command above HF_CUTOFF_HZ exceeds this [valve units,
#: ±1 full scale]: a tenth of full scale, far above what sensor noise puts there.
HF_FLAG = 0.1
HF_CUTOFF_HZ = 5.0
#: Margins of the claims that need one (see the module docstring).
MUCH_BETTER_FACTOR = 2.0
SET4_NEAR_SET3 = 1.10
LOOPS_SIMILAR = 1.15


class Parameter(NamedTuple):
    """One sampled quantity: range [lo, hi] in SI units, log or linear scale, integer or not."""

    name: str
    lo: float
    hi: float
    log: bool = False
    integer: bool = False
    unit: str = ""

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map LHS coordinates u ∈ [0, 1) to values in [lo, hi]."""
        u = np.asarray(u, dtype=float)
        if self.integer:
            return np.minimum(np.floor(self.lo + u * (self.hi - self.lo + 1)), self.hi)
        if self.log:
            return np.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)


#: The quantities the paper does not give, and their plausible ranges (reasons: docs/claims.md).
PARAMETERS: tuple[Parameter, ...] = (
    Parameter("bulk_modulus_pa", 5e8, 1.4e9, log=True, unit="Pa"),
    Parameter("cross_leakage_m3_s_pa", 1e-14, 2e-12, log=True, unit="m^3/(s*Pa)"),
    Parameter("null_leakage_scale", 0.2, 2.0, log=True, unit="x model"),
    Parameter("flow_gain_scale", 0.85, 1.15, unit="x model"),
    Parameter("nominal_flow_gain_error", -0.2, 0.2, unit="belief/plant - 1"),
    Parameter("interface_stiffness_nm_rad", 20.0, 80.0, log=True, unit="N*m/rad"),
    Parameter("human_stiffness_nm_rad", 9.0, 90.0, log=True, unit="N*m/rad"),
    Parameter("human_damping_nms_rad", 0.45, 2.7, log=True, unit="N*m*s/rad"),
    Parameter("human_inertia_kgm2", 0.045, 0.225, log=True, unit="kg*m^2"),
    Parameter("coulomb_nm", 0.03, 1.5, log=True, unit="N*m"),
    Parameter("viscous_nms_rad", 0.3, 1.2, log=True, unit="N*m*s/rad"),
    Parameter("human_speed_rad_s", 0.08, 0.3, unit="rad/s rms"),
    Parameter("human_bandwidth_hz", 0.2, 1.0, unit="Hz"),
    Parameter("theta1_min_nm_rad", 20.0, 40.0, unit="N*m/rad"),
    Parameter("force_noise_nm", 0.01, 0.2, log=True, unit="N*m (1 sigma)"),
    Parameter("delay_samples", 0, 1, integer=True, unit="samples"),
)
PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)


class RunDef(NamedTuple):
    """One controller run of a sample: experiment, high- and low-level loop, payload [kg]."""

    experiment: str
    high: str | None
    low: str
    payload_kg: float


#: The runs a sample needs, by name.  Set3's FARC+C1 is Set2's (same plant, no payload).
RUNS: dict[str, RunDef] = {
    "set1_c1": RunDef("set1", None, "c1", 0.0),
    "set1_c2": RunDef("set1", None, "c2", 0.0),
    "set1_c3": RunDef("set1", None, "c3", 0.0),
    "set2_fdrc_c1": RunDef("set2", "fdrc", "c1", 0.0),
    "set2_farc_c1": RunDef("set2", "farc", "c1", 0.0),
    "set3_farc_c2": RunDef("set3", "farc", "c2", 0.0),
    "set3_farc_c3": RunDef("set3", "farc", "c3", 0.0),
    "set4_farc_c1": RunDef("set4", "farc", "c1", 1.72),
    "set4_farc_c2": RunDef("set4", "farc", "c2", 1.72),
    "set4_farc_c3": RunDef("set4", "farc", "c3", 1.72),
}

_SET3 = ("set2_farc_c1", "set3_farc_c2", "set3_farc_c3")
_SET4 = ("set4_farc_c1", "set4_farc_c2", "set4_farc_c3")


def _margin_set1_ranking(e: Mapping[str, float]) -> float:
    return min(math.log(e["set1_c1"] / e["set1_c2"]), math.log(e["set1_c2"] / e["set1_c3"]))


def _margin_arc_drc_vs_pid(e: Mapping[str, float]) -> float:
    return math.log(e["set1_c1"] / max(e["set1_c2"], e["set1_c3"])) - math.log(MUCH_BETTER_FACTOR)


def _margin_farc_vs_fdrc(n: Mapping[str, float]) -> float:
    return math.log(n["set2_fdrc_c1"] / n["set2_farc_c1"])


def _lowest(keys: tuple[str, str, str]) -> Callable[[Mapping[str, float]], float]:
    def margin(n: Mapping[str, float]) -> float:
        return math.log(min(n[keys[0]], n[keys[1]]) / n[keys[2]])

    return margin


def _margin_set4_near_set3(n: Mapping[str, float]) -> float:
    return math.log(SET4_NEAR_SET3) - abs(math.log(n["set4_farc_c3"] / n["set3_farc_c3"]))


def _margin_loops_similar(n: Mapping[str, float]) -> float:
    spread = max(math.log(max(n[k] for k in ks) / min(n[k] for k in ks)) for ks in (_SET3, _SET4))
    return math.log(LOOPS_SIMILAR) - spread


@dataclass(frozen=True)
class Claim:
    """A claim of the paper as a predicate: it holds on a sample where ``margin(values) > 0``.

    ``metric``: the run metric the margin reads (``track_err_rms_rad`` or ``f_hm_nrms``);
    ``runs``: the runs of :data:`RUNS` it compares.
    """

    id: str
    statement: str
    metric: str
    runs: tuple[str, ...]
    margin: Callable[[Mapping[str, float]], float]


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "set1_ranking",
        "Set1 tracking: C3 (ARC) < C2 (DRC) < C1 (PID) in rms tracking error",
        "track_err_rms_rad",
        ("set1_c1", "set1_c2", "set1_c3"),
        _margin_set1_ranking,
    ),
    Claim(
        "set1_arc_drc_vs_pid",
        f"Set1 tracking: ARC and DRC are much better than PID (rms error at least {MUCH_BETTER_FACTOR:g}x smaller)",
        "track_err_rms_rad",
        ("set1_c1", "set1_c2", "set1_c3"),
        _margin_arc_drc_vs_pid,
    ),
    Claim(
        "farc_vs_fdrc",
        "FARC < FDRC in the normalised interaction force (Set2, both over C1)",
        "f_hm_nrms",
        ("set2_fdrc_c1", "set2_farc_c1"),
        _margin_farc_vs_fdrc,
    ),
    Claim(
        "set3_c3_lowest",
        "FARC+C3 has the lowest normalised interaction force in Set3 (against FARC+C1, FARC+C2)",
        "f_hm_nrms",
        _SET3,
        _lowest(_SET3),
    ),
    Claim(
        "set4_c3_lowest",
        "FARC+C3 has the lowest normalised interaction force in Set4 (1.72 kg payload)",
        "f_hm_nrms",
        _SET4,
        _lowest(_SET4),
    ),
    Claim(
        "set4_near_set3",
        f"FARC+C3 in Set4 is within {100 * (SET4_NEAR_SET3 - 1):.0f} % of Set3 (consistent under load)",
        "f_hm_nrms",
        ("set3_farc_c3", "set4_farc_c3"),
        _margin_set4_near_set3,
    ),
    Claim(
        "loops_similar",
        f"The low-level loops barely differ: in Set3 and in Set4 the FARC rows are within "
        f"{100 * (LOOPS_SIMILAR - 1):.0f} % of each other",
        "f_hm_nrms",
        _SET3 + _SET4,
        _margin_loops_similar,
    ),
)
CLAIM_IDS = tuple(c.id for c in CLAIMS)


# --------------------------------------------------------------------------- the design


def check_claim_ids(ids: Sequence[str] | None) -> tuple[Claim, ...]:
    """The claims named by ``ids`` (None: all), or a ParameterError naming the unknown ones."""
    if ids is None:
        return CLAIMS
    unknown = [i for i in ids if i not in CLAIM_IDS]
    if unknown or not ids:
        raise ParameterError(f"unknown claim id(s) {unknown or ids}; valid: {', '.join(CLAIM_IDS)}")
    return tuple(c for c in CLAIMS if c.id in ids)


def parameters_with(ranges: Mapping[str, tuple[float, float]] | None = None) -> tuple[Parameter, ...]:
    """PARAMETERS with some ranges replaced; an unknown name, an empty or inverted range, or a
    non-positive bound of a log-scale one is a ParameterError."""
    ranges = dict(ranges or {})
    unknown = sorted(set(ranges) - set(PARAMETER_NAMES))
    if unknown:
        raise ParameterError(f"unknown parameter(s) {unknown} for --range; valid: {', '.join(PARAMETER_NAMES)}")
    out = []
    for p in PARAMETERS:
        lo, hi = ranges.get(p.name, (p.lo, p.hi))
        lo, hi = float(lo), float(hi)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ParameterError(f"range of {p.name} = [{lo:g}, {hi:g}] must be finite")
        if lo == hi:
            raise ParameterError(f"range of {p.name} = [{lo:g}, {hi:g}] is empty; give lo < hi")
        if lo > hi:
            raise ParameterError(f"range of {p.name} = [{lo:g}, {hi:g}] is inverted; give lo < hi")
        if p.log and lo <= 0:
            raise ParameterError(f"range of {p.name} is log-scale and needs lo > 0, got {lo:g}")
        if p.integer and (lo != int(lo) or hi != int(hi) or lo < 0):
            raise ParameterError(f"range of {p.name} = [{lo:g}, {hi:g}] must be whole numbers >= 0")
        out.append(p._replace(lo=lo, hi=hi))
    return tuple(out)


def draw_samples(n: int, params: Sequence[Parameter], seed: int = 0) -> list[dict[str, float]]:
    """``n`` Latin-hypercube samples of ``params`` (one stratum per sample in every dimension)."""
    from scipy.stats import qmc

    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError(f"runs = {n!r} must be a whole number >= 1")
    u = qmc.LatinHypercube(d=len(params), rng=np.random.default_rng(seed)).random(n)
    cols = [p.from_unit(u[:, j]) for j, p in enumerate(params)]
    return [
        {p.name: (int(c[i]) if p.integer else float(c[i])) for p, c in zip(params, cols)} | {"sample": i}
        for i in range(n)
    ]


# --------------------------------------------------------------------------- one run


def build_sample_model(
    sample: Mapping[str, float], payload_kg: float, model_path: str | None = None, *, detached: bool = False
):
    """The plant of one sample: the model's MJCF edited through MjSpec, impedance human
    (``detached``: interface stiffness 0, as Set1).

    Bulk modulus, cross-piston leakage, friction and viscous damping are set; the valve's flow
    gains and null leakage are scaled, on the ``hyd_*`` numerics or, for a model that gives
    its valve by data sheet, on its rated flow and internal leakage; the interface spring,
    the muscle's kp, kv and the limb's armature are set.  Returns a validated KneeExoModel.
    """
    from .human import apply_human_model
    from .model import _compile, load_spec, validate

    spec, path, sha = load_spec(model_path)

    def numeric(name: str):
        return spec.numeric(name)

    def scale(names: Sequence[str], factor: float) -> None:
        for name in names:
            num = numeric(name)
            num.data = [float(num.data[0]) * factor]

    def set_num(name: str, value: float) -> None:
        num = numeric(name)
        if num is None:
            raise ParameterError(f"model {path} lacks <numeric name={name!r}> needed by the claims study")
        num.data = [float(value)]

    set_num("hyd_bulk_modulus_pa", sample["bulk_modulus_pa"])
    set_num("hyd_leakage_m3_s_pa", sample["cross_leakage_m3_s_pa"])
    set_num("knee_coulomb_nm", sample["coulomb_nm"])
    if numeric("hyd_flow_gain_1") is not None:
        scale(("hyd_flow_gain_1", "hyd_flow_gain_2"), sample["flow_gain_scale"])
    else:
        scale(("valve_rated_flow_m3_s",), sample["flow_gain_scale"])
    if numeric("hyd_null_leakage_m3_s_pa") is not None:
        scale(("hyd_null_leakage_m3_s_pa",), sample["null_leakage_scale"])
    else:
        scale(("valve_internal_leakage_m3_s",), sample["null_leakage_scale"])
    knee = spec.joint("knee")
    damping = np.array(knee.damping, dtype=float)  # MuJoCo 4: [linear, …] coefficients
    damping[0] = sample["viscous_nms_rad"]
    knee.damping = damping
    spec.body("payload").mass = float(payload_kg)
    tendon = spec.tendon("hmi")
    stiff = np.array(tendon.stiffness, dtype=float)
    stiff[0] = 0.0 if detached else sample["interface_stiffness_nm_rad"]
    tendon.stiffness = stiff
    edits = apply_human_model(spec, "impedance")
    muscle = spec.actuator("human_muscle")
    kp, kv = float(sample["human_stiffness_nm_rad"]), float(sample["human_damping_nms_rad"])
    gain, bias = list(muscle.gainprm), list(muscle.biasprm)
    gain[0], bias[1], bias[2] = kp, -kp, -kv
    muscle.gainprm, muscle.biasprm = gain, bias
    spec.joint("human_knee").armature = float(sample["human_inertia_kgm2"])
    edits.update({k: v for k, v in sample.items() if k != "sample"}, payload_kg=float(payload_kg))
    return validate(_compile(spec, str(path)), path, sha, edits)


def command_hf_rms(u: np.ndarray, sample_time_s: float, skip_s: float = 1.0) -> float:
    """rms of the valve command's content above HF_CUTOFF_HZ [valve units], after ``skip_s``.

    A 4th-order Butterworth high-pass, run forward and backward (no phase lag, no start
    transient of its own), on the command after the start transient.
    """
    from scipy import signal

    x = np.asarray(u, dtype=float)[int(round(skip_s / sample_time_s)) :]
    nyq = 0.5 / sample_time_s
    if x.size < 32 or HF_CUTOFF_HZ >= nyq:
        return 0.0
    sos = signal.butter(4, HF_CUTOFF_HZ / nyq, btype="highpass", output="sos")
    return float(np.sqrt(np.mean(signal.sosfiltfilt(sos, x) ** 2)))


def run_job(sample: dict[str, float], run: str, duration_s: float, model_path: str | None = None) -> dict[str, Any]:
    """One controller run of one sample, in a worker; never raises for a bad run.

    Returns {sample, run, status, message, f_hm_nrms, track_err_rms_rad,
    valve_saturated_fraction (whole run), valve_saturated_fraction_from_1s, u_hf_rms, flagged,
    wall_time_s}.
    """
    from .control import make_controller
    from .experiments import set1_reference
    from .human import Hold, SmoothRandom
    from .metrics import run_metrics
    from .sim import simulate

    t0 = time.perf_counter()
    rd = RUNS[run]
    row: dict[str, Any] = {"sample": int(sample["sample"]), "run": run, "status": "failed", "message": ""}
    try:
        km = build_sample_model(sample, rd.payload_kg, model_path, detached=rd.experiment == "set1")
        sensors = SensorParams(force_noise_nm=float(sample["force_noise_nm"]))
        ts = sensors.sample_time_s
        plant_hyd = km.hyd
        err = float(sample["nominal_flow_gain_error"])
        belief = dataclasses.replace(
            plant_hyd, flow_gain_1=plant_hyd.flow_gain_1 * (1 + err), flow_gain_2=plant_hyd.flow_gain_2 * (1 + err)
        )
        seed = int(sample["sample"])
        if rd.experiment == "set1":
            ctrl = make_controller(None, rd.low, belief, reference=set1_reference, sample_time_s=ts)
            human = Hold(set1_reference(0.0)[0])
        else:
            lo, hi = km.q_range_rad
            ctrl = make_controller(
                rd.high,
                rd.low,
                belief,
                sample_time_s=ts,
                alpha1_min_rad=lo,
                alpha1_max_rad=hi,
                theta1_min_nm_rad=float(sample["theta1_min_nm_rad"]),
            )
            human = SmoothRandom(
                seed=seed,
                duration_s=duration_s,
                rms_speed_rad_s=float(sample["human_speed_rad_s"]),
                bandwidth_hz=float(sample["human_bandwidth_hz"]),
            )
        res = simulate(
            km,
            ctrl,
            human,
            duration_s=duration_s,
            sensors=sensors,
            seed=seed,
            record_poses=False,
            delay_samples=int(sample["delay_samples"]),
        )
        m = run_metrics(res.trajectory, km.hyd.valve_limit)
        traj = res.trajectory
        hf = command_hf_rms(traj["u"], ts)
        late = traj["t_s"] >= 1.0
        sat = float(np.mean(np.abs(traj["u"][late]) >= km.hyd.valve_limit)) if late.any() else 0.0
        row.update(
            status=res.status,
            message=" ".join(res.message.split()),
            f_hm_nrms=m["f_hm_nrms"],
            track_err_rms_rad=m["track_err_rms_rad"],
            valve_saturated_fraction=m["valve_saturated_fraction"],
            valve_saturated_fraction_from_1s=sat,
            u_hf_rms=hf,
            flagged=bool(sat > SATURATION_FLAG or hf > HF_FLAG),
        )
    except Exception as exc:  # a bad sample: record it, the study goes on
        row.update(message=" ".join(f"{type(exc).__name__}: {exc}".split()))
    row["wall_time_s"] = time.perf_counter() - t0
    return row


# --------------------------------------------------------------------------- evaluation


def _number(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def claim_margins(claim: Claim, runs: Mapping[str, Mapping[str, Any]]) -> tuple[str, float]:
    """(state, margin) of ``claim`` on one sample's runs {run name: row}: state "ok" (margin
    finite), "flagged" (a run it compares is flagged) or "failed" (a run is missing, failed,
    or its metric is not a positive number)."""
    rows = [runs.get(r) for r in claim.runs]
    if any(r is None or r.get("status") != "completed" for r in rows):
        return "failed", math.nan
    values = {name: _number(r.get(claim.metric)) for name, r in zip(claim.runs, rows)}
    if not all(math.isfinite(v) and v > 0 for v in values.values()):
        return "failed", math.nan
    if any(r.get("flagged") for r in rows):
        return "flagged", math.nan
    return "ok", claim.margin(values)


def evaluate(
    claims: Sequence[Claim], samples: Sequence[Mapping[str, float]], rows: Sequence[Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """Each claim's holds fraction, Wilson 95 % interval, counts and drivers (module docstring)."""
    from .stats import binomial_interval, spearman

    by_sample: dict[int, dict[str, Mapping[str, Any]]] = {}
    for r in rows:
        by_sample.setdefault(int(r["sample"]), {})[r["run"]] = r
    names = [n for n in samples[0] if n != "sample"] if samples else []
    out = []
    for c in claims:
        margins, used, flagged, failed = [], [], 0, 0
        for s in samples:
            state, m = claim_margins(c, by_sample.get(int(s["sample"]), {}))
            if state == "flagged":
                flagged += 1
            elif state == "failed":
                failed += 1
            else:
                margins.append(m)
                used.append(s)
        n = len(margins)
        holds = int(sum(m > 0 for m in margins))
        lo, hi = binomial_interval(holds, n)
        rho = {p: spearman([s[p] for s in used], margins) for p in names}
        ranked = sorted((p for p in rho if math.isfinite(rho[p])), key=lambda p: -abs(rho[p]))
        out.append(
            {
                "id": c.id,
                "statement": c.statement,
                "holds_fraction": holds / n if n else math.nan,
                "ci95": [lo, hi],
                "n_runs": n,
                "n_holds": holds,
                "n_flagged": flagged,
                "n_failed": failed,
                "drivers": [{"parameter": p, "spearman": rho[p]} for p in ranked[:3]],
                "margin_median": float(np.median(margins)) if n else math.nan,
            }
        )
    return out


def render_markdown(results: Sequence[Mapping[str, Any]], design: Mapping[str, Any]) -> str:
    lines = [
        f"# The paper's claims over {design['runs']} plausible plants and humans",
        "",
        f"Latin hypercube over {len(design['parameters'])} quantities (seed {design['seed']}), "
        f"{design['duration_s']:g} s per run, impedance human; every controller of a sample runs on the same plant, "
        "human and noise. A sample is flagged for a claim when one of its runs has, after its first second, the valve saturated more than "
        f"{100 * SATURATION_FLAG:g} % of the time or an rms valve command above {HF_CUTOFF_HZ:g} Hz of more than "
        f"{HF_FLAG:g} of full scale (a limit cycle); flagged and failed samples are not in the fraction. "
        "Interval: Wilson 95 %. Drivers: Spearman rank correlation of the claim's margin with each sampled quantity.",
        "",
        "| claim | statement | holds | 95 % CI | n | flagged | failed | drivers (Spearman ρ) |",
        "|---|---|---:|---|---:|---:|---:|---|",
    ]
    for r in results:
        lo, hi = r["ci95"]
        drivers = ", ".join(f"{d['parameter']} {d['spearman']:+.2f}" for d in r["drivers"])
        frac = f"{r['holds_fraction']:.2f}" if r["n_runs"] else "–"
        ci = f"[{lo:.2f}, {hi:.2f}]" if r["n_runs"] else "–"
        lines.append(
            f"| `{r['id']}` | {r['statement']} | {frac} | {ci} | {r['n_runs']} | {r['n_flagged']} "
            f"| {r['n_failed']} | {drivers} |"
        )
    lines += ["", "Sampled ranges:", "", "| quantity | low | high | scale |", "|---|---:|---:|---|"]
    for p in design["parameters"]:
        scale = "integer" if p["integer"] else ("log" if p["log"] else "linear")
        lines.append(f"| `{p['name']}` [{p['unit']}] | {p['lo']:g} | {p['hi']:g} | {scale} |")
    return "\n".join(lines) + "\n"


def write_figure(path: Path, results: Sequence[Mapping[str, Any]], samples, rows, claims) -> bool:
    """claims.png: each claim's fraction with its interval, and its margin against its top driver.
    Returns False (and writes nothing) if matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    by_sample: dict[int, dict[str, Mapping[str, Any]]] = {}
    for r in rows:
        by_sample.setdefault(int(r["sample"]), {})[r["run"]] = r
    n = len(results)
    cols = 4
    nrows = 1 + math.ceil(n / cols)
    fig = plt.figure(figsize=(4 * cols, 3.2 * nrows))
    ax = fig.add_subplot(nrows, 1, 1)
    ys = np.arange(n)
    frac = np.array([r["holds_fraction"] for r in results], dtype=float)
    lo = np.array([r["ci95"][0] for r in results], dtype=float)
    hi = np.array([r["ci95"][1] for r in results], dtype=float)
    ax.barh(ys, np.nan_to_num(frac), color="#4c72b0")
    ax.errorbar(np.nan_to_num(frac), ys, xerr=[np.nan_to_num(frac - lo), np.nan_to_num(hi - frac)], fmt="none", c="k")
    for y, r in zip(ys, results):
        ax.text(
            1.01,
            y,
            f"n = {r['n_runs']}, flagged {r['n_flagged']}",
            va="center",
            fontsize=8,
            transform=ax.get_yaxis_transform(),
        )
    ax.set_yticks(ys, [r["id"] for r in results])
    ax.set_xlim(0, 1)
    ax.invert_yaxis()
    ax.set_xlabel("fraction of plausible plants where the claim holds (95 % Wilson interval)")
    claim_by_id = {c.id: c for c in claims}
    for i, r in enumerate(results):
        a = fig.add_subplot(nrows, cols, cols + 1 + i)
        if not r["drivers"]:
            a.set_title(r["id"], fontsize=9)
            a.text(0.5, 0.5, "too few unflagged samples", ha="center", va="center", transform=a.transAxes)
            a.set_axis_off()
            continue
        p = r["drivers"][0]["parameter"]
        xs, ms = [], []
        for s in samples:
            state, m = claim_margins(claim_by_id[r["id"]], by_sample.get(int(s["sample"]), {}))
            if state == "ok":
                xs.append(s[p])
                ms.append(m)
        a.scatter(xs, ms, s=10, c=["#55a868" if m > 0 else "#c44e52" for m in ms])
        a.axhline(0.0, c="k", lw=0.8)
        a.set_xlabel(p, fontsize=8)
        a.set_ylabel("margin (> 0: holds)", fontsize=8)
        a.set_title(f"{r['id']} (ρ = {r['drivers'][0]['spearman']:+.2f})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------- the study


class RunsFile:
    """DIR/runs.jsonl: one JSON line per finished job, appended with one write and fsync; a torn
    last line (a kill mid-write) is dropped on open, and that job is run again."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: dict[tuple[int, str], dict] = {}
        if path.exists():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):
                keep = data.rfind(b"\n") + 1
                with path.open("r+b") as fh:
                    fh.truncate(keep)
                    os.fsync(fh.fileno())
                data = data[:keep]
            for line in data.decode("utf-8").splitlines():
                if line.strip():
                    r = json.loads(line)
                    self.rows[(int(r["sample"]), r["run"])] = r
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, row: dict) -> None:
        line = json.dumps(to_json_types(row), sort_keys=True, allow_nan=False) + "\n"
        os.write(self._fd, line.encode("utf-8"))
        os.fsync(self._fd)
        self.rows[(int(row["sample"]), row["run"])] = row

    def close(self) -> None:
        os.close(self._fd)


def _design(runs: int, duration_s: float, seed: int, params: Sequence[Parameter], model_sha: str) -> dict:
    return {
        "schema": SCHEMA,
        "runs": runs,
        "duration_s": duration_s,
        "seed": seed,
        "model_sha256": model_sha,
        "parameters": [p._asdict() for p in params],
    }


def run_claims(
    out_dir: str | Path,
    *,
    runs: int = 32,
    duration_s: float = 20.0,
    seed: int = 0,
    claim_ids: Sequence[str] | None = None,
    ranges: Mapping[str, tuple[float, float]] | None = None,
    model_path: str | Path | None = None,
    workers: int | None = None,
    scheduler: Any = None,
    executor: Any = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run (or resume) a claims study in ``out_dir`` and write claims.json, claims.md, claims.png.

    Only the runs the chosen claims compare are simulated.  ``executor``: an
    :class:`exo_mj.parallel.Executor` to use instead of one made from ``workers``/``scheduler``
    (left open).  Raises ParameterError for bad
    options, or when ``out_dir`` holds a study with another design; KeyboardInterrupt after
    writing what has finished (the next call resumes).
    """
    import hashlib

    from .model import DEFAULT_MODEL_PATH
    from .parallel import check_executor_args, make_executor, run_jobs
    from .record import write_result_json
    from .runner import prepare_out_dir

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ParameterError(f"runs = {runs!r} must be a whole number >= 1")
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and 0 < duration_s <= MAX_DURATION_S):
        raise ParameterError(f"duration = {duration_s!r} s must be in (0, {MAX_DURATION_S:g}] s")
    claims = check_claim_ids(claim_ids)
    params = parameters_with(ranges)
    check_executor_args(workers, scheduler)
    mpath = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
    try:
        sha = hashlib.sha256(mpath.read_bytes()).hexdigest()
    except OSError as exc:
        raise ParameterError(f"cannot read model {mpath}: {exc.strerror or exc}") from None
    out = prepare_out_dir(out_dir)
    design = _design(runs, float(duration_s), seed, params, sha)
    dpath = out / DESIGN_JSON
    if dpath.exists():
        old = json.loads(dpath.read_text())
        if {k: v for k, v in old.items() if k != "samples"} != design:
            raise ParameterError(
                f"{out} holds a claims study with another design (runs, duration, seed, ranges or model); "
                "give the same options to resume it, or a new --out"
            )
    samples = draw_samples(runs, params, seed)
    design_text = json.dumps({**design, "samples": samples}, indent=2, sort_keys=True) + "\n"
    atomic_write_text(dpath, design_text)
    needed = sorted({r for c in claims for r in c.runs}, key=list(RUNS).index)
    store = RunsFile(out / RUNS_JSONL)
    todo = [(s, r) for s in samples for r in needed if (s["sample"], r) not in store.rows]
    total, t0 = len(samples) * len(needed), time.perf_counter()
    done0 = total - len(todo)
    log(
        f"claims: {runs} samples x {len(needed)} runs = {total} runs of {duration_s:g} s; "
        f"{done0} already in {out / RUNS_JSONL}, {len(todo)} to run"
    )
    interrupted = False
    counter = {"n": 0}

    def on_result(key: tuple[int, str], row: dict) -> None:
        if row.get("status") == "interrupted":
            return  # not recorded: redone on resume
        store.append(row)
        counter["n"] += 1
        k = counter["n"]
        el = time.perf_counter() - t0
        eta = el / k * (len(todo) - k)
        log(
            f"[{done0 + k}/{total}] sample {key[0]} {key[1]}: {row['status']}"
            f"{' (flagged)' if row.get('flagged') else ''} at {el:.0f} s, ~{eta:.0f} s left"
        )

    mp = None if model_path is None else str(model_path)
    try:
        if todo:
            with contextlib.nullcontext(executor) if executor is not None else make_executor(workers, scheduler) as ex:
                log(f"claims: running on {ex.describe()}")
                try:
                    run_jobs(
                        ex, run_job, [((s["sample"], r), (s, r, float(duration_s), mp)) for s, r in todo], on_result
                    )
                except KeyboardInterrupt:
                    interrupted = True
    finally:
        store.close()
    rows = list(store.rows.values())
    results = evaluate(claims, samples, rows)
    wall = [float(r.get("wall_time_s", math.nan)) for r in rows]
    study = {
        "schema": SCHEMA,
        "flags": {
            "saturated_fraction_gt": SATURATION_FLAG,
            "command_hf_rms_gt": HF_FLAG,
            "hf_cutoff_hz": HF_CUTOFF_HZ,
        },
        "complete": len(store.rows) >= total and not interrupted,
        "runs_done": len(rows),
        "runs_total": total,
        "run_wall_time_s_mean": float(np.nanmean(wall)) if rows else math.nan,
        "wall_time_s": time.perf_counter() - t0,
    }
    write_result_json(out / "study.json", study)
    atomic_write_text(out / "claims.json", json.dumps(to_json_types(results), indent=2, allow_nan=False) + "\n")
    (out / "claims.md").write_text(render_markdown(results, design))
    write_figure(out / "claims.png", results, samples, rows, claims)
    if interrupted:
        raise KeyboardInterrupt
    return {**study, "claims": results}
