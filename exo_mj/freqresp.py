"""Measured frequency responses of the closed loops: low-level bandwidth and transparency.

Two measurements, both on the MuJoCo plant with the sampled, quantised, noisy sensors the
controllers see, both from a periodic multisine so that every tone falls on a bin of the
spectral estimate:

* **low level** (``loop="low"``): the motion loop alone (C1, C2 or C3, as in Set1), human
  detached (interface stiffness 0); input the reference x2d [rad], output the knee angle
  q [rad].  H(jω) = Q/X2d; its −3 dB bandwidth is what the paper calls "about 20 rad/s".
* **force loop** (``loop="force"``): the full cascade (FDRC or FARC over C1, C2 or C3) with
  the human attached; input the human's velocity q̇_h [rad/s], output the interaction torque
  F_hm = K·(q_h − q) [N·m].  Z(jω) = F_hm/q̇_h [N·m·s/rad], the interaction impedance felt by
  the human (called the interaction admittance in the project's issue; its magnitude has the
  unit of the paper's Table 1 index).  |Z| → 0 is a transparent exoskeleton; a machine that
  does not move at all gives |Z| = K/ω.

Estimation (:func:`estimate_response`): the H1 estimate H = S_xy/S_xx with S from
``scipy.signal.csd`` and ``scipy.signal.welch`` over whole periods of the excitation
(rectangular window, no overlap, first ``transient_periods`` periods dropped), and the
magnitude-squared coherence γ² = |S_xy|²/(S_xx·S_yy) from ``scipy.signal.coherence`` with the
same segments.  With a periodic input and a rectangular window of one period there is no
leakage; γ² < 1 measures what is not a linear response to the input (noise, quantisation,
nonlinearity, limit cycles), and the estimate is trustworthy where γ² is close to 1.

Outputs (:func:`write_outputs`): ``freqresp.json``, ``freqresp.csv`` (one row per response
and tone), ``bode.png`` (with matplotlib) and ``freqresp.rrd`` (Rerun: each run's input and
output on the ``time`` timeline, the Bode data on the ``omega_mrad_s`` sequence timeline).
"""

from __future__ import annotations

import csv
import math
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .human import Hold, SumOfSines
from .params import MAX_DURATION_S, ParameterError, SensorParams

LOOPS = ("low", "force")
#: The paper's statement about its low-level loops' closed-loop bandwidth [rad/s].
PAPER_BANDWIDTH_RAD_S = 20.0
#: Coherence above which an estimate counts as reliable: the normalised random error of |H1|
#: from n averages is √(1 − γ²)/(|γ|·√(2n)) (Bendat & Piersol, Random Data, Eq. 9.90), 12 % at
#: γ² = 0.9 with the default 4 averages.
COHERENCE_MIN = 0.9
#: One period of the excitation in samples: 1024 · 10 ms = 10.24 s, a tone spacing of
#: 0.098 Hz (0.61 rad/s), below the slowest human motion of interest.
PERIOD_SAMPLES = 1024
#: Default measurement: one period to let the transient die out, then four averaged periods.
DEFAULT_PERIODS = 5
TRANSIENT_PERIODS = 1


@dataclass(frozen=True)
class Excitation:
    """A multisine on the period grid: tones log-spaced in [f_lo_hz, f_hi_hz], each with the
    same velocity amplitude v_tone = rms_velocity·√(2/N) unless that exceeds ``max_amplitude``
    (low tones), random phases from ``seed``, around ``offset``.

    Units: the signal's unit is rad (an angle); ``rms_velocity`` is in rad/s.
    """

    f_lo_hz: float
    f_hi_hz: float
    n_tones: int
    rms_velocity: float
    max_amplitude: float
    offset: float
    seed: int = 0
    period_samples: int = PERIOD_SAMPLES
    sample_time_s: float = 0.01

    def __post_init__(self) -> None:
        nyquist = 0.5 / self.sample_time_s
        if not (0 < self.f_lo_hz < self.f_hi_hz < nyquist):
            raise ParameterError(
                f"excitation band [{self.f_lo_hz}, {self.f_hi_hz}] Hz must satisfy 0 < f_lo < f_hi < {nyquist:g} Hz"
            )
        if not (isinstance(self.n_tones, int) and self.n_tones >= 1):
            raise ParameterError(f"n_tones = {self.n_tones!r} must be a whole number >= 1")
        if not (self.rms_velocity > 0 and self.max_amplitude > 0):
            raise ParameterError("excitation rms_velocity and max_amplitude must be > 0")

    @property
    def period_s(self) -> float:
        return self.period_samples * self.sample_time_s

    @property
    def bins(self) -> np.ndarray:
        """The excited bins k (tone frequency k/period): log-spaced, distinct, ≥ 1."""
        t = self.period_s
        k = np.unique(np.round(np.geomspace(self.f_lo_hz * t, self.f_hi_hz * t, self.n_tones)).astype(int))
        return k[k >= 1]

    def motion(self) -> SumOfSines:
        """The multisine as a human motion / reference: t → (value, rate), vectorised."""
        k = self.bins
        f = k / self.period_s
        v_tone = self.rms_velocity * math.sqrt(2.0 / len(k))
        amp = np.minimum(v_tone / (2 * math.pi * f), self.max_amplitude)
        phases = np.random.default_rng(self.seed).uniform(-math.pi, math.pi, len(k))
        return SumOfSines(
            amplitudes_rad=tuple(map(float, amp)),
            frequencies_hz=tuple(map(float, f)),
            phases_rad=tuple(map(float, phases)),
            offset_rad=float(self.offset),
        )

    def describe(self) -> dict[str, Any]:
        return {**asdict(self), "period_s": self.period_s, "tone_bins": self.bins.tolist()}


def low_level_excitation(seed: int = 0, sample_time_s: float = 0.01) -> Excitation:
    """Reference for the low level: 0.1–20 Hz (0.6–126 rad/s, beyond the paper's 20 rad/s by a
    factor of 6), 24 log-spaced tones (21 distinct bins of the 10.24 s period), 0.1 rad/s rms (Set1's cruise speed), at most 0.02 rad per tone,
    around 0.25 rad (the middle of Set1's 0 → 0.5 rad move)."""
    return Excitation(0.1, 20.0, 24, 0.1, 0.02, 0.25, seed, PERIOD_SAMPLES, sample_time_s)


def force_loop_excitation(seed: int = 0, sample_time_s: float = 0.01) -> Excitation:
    """Human intent for the force loop: 0.1–10 Hz, 24 log-spaced tones (20 distinct bins),
    0.2 rad/s rms (the Table 1
    human moves at 0.15 rad/s rms), at most 0.1 rad per tone, around 0.4 rad (as Set2–4)."""
    return Excitation(0.1, 10.0, 24, 0.2, 0.1, 0.4, seed, PERIOD_SAMPLES, sample_time_s)


@dataclass(frozen=True)
class FrequencyResponse:
    """An estimated frequency response at the excited tones (arrays of equal length)."""

    name: str  #: e.g. "c1" (low level) or "farc_c3" (force loop)
    input_name: str  #: e.g. "x2d_rad" or "qhdot_rad_s"
    output_name: str  #: e.g. "q_rad" or "f_hm_nm"
    unit: str  #: unit of H
    frequency_hz: np.ndarray
    response: np.ndarray  #: complex H1 estimate
    coherence: np.ndarray  #: γ² in [0, 1]
    n_averages: int  #: periods averaged

    @property
    def omega_rad_s(self) -> np.ndarray:
        return 2 * math.pi * self.frequency_hz

    @property
    def magnitude(self) -> np.ndarray:
        return np.abs(self.response)

    @property
    def magnitude_db(self) -> np.ndarray:
        return 20 * np.log10(self.magnitude)

    @property
    def phase_deg(self) -> np.ndarray:
        """Unwrapped from the lowest tone up."""
        return np.degrees(np.unwrap(np.angle(self.response)))


def estimate_response(
    x: np.ndarray,
    y: np.ndarray,
    sample_time_s: float,
    period_samples: int,
    bins: Sequence[int],
    transient_periods: int = TRANSIENT_PERIODS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """H1 estimate and coherence of y/x at the excited ``bins`` (see the module docstring).

    Returns (frequencies [Hz], H, γ², number of averaged periods).  Needs at least two whole
    periods after the transient (coherence from one segment is 1 by construction).
    """
    from scipy import signal  # imported here: the CLI imports this module to build its parser

    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n_avg = len(x) // period_samples - transient_periods
    if n_avg < 2:
        raise ParameterError(
            f"{len(x)} samples hold {len(x) // period_samples} periods of {period_samples}; "
            f"need >= {transient_periods + 2} ({transient_periods} transient + 2 averaged)"
        )
    start = transient_periods * period_samples
    stop = start + n_avg * period_samples
    x, y = x[start:stop], y[start:stop]
    fs = 1.0 / sample_time_s
    kw = dict(fs=fs, window="boxcar", nperseg=period_samples, noverlap=0, detrend="constant")
    f, sxx = signal.welch(x, **kw)
    _, sxy = signal.csd(x, y, **kw)  # scipy: S_xy = E[conj(X)·Y]
    _, coh = signal.coherence(x, y, **kw)
    k = np.asarray(bins, dtype=int)
    return f[k], sxy[k] / sxx[k], coh[k], n_avg


def bandwidth_rad_s(omega_rad_s: np.ndarray, magnitude: np.ndarray) -> float:
    """The −3 dB bandwidth of a tracking loop (ideal gain 1): the lowest frequency at which |H|
    falls below 1/√2, interpolated linearly in (log ω, dB) between the two tones around the
    crossing.  NaN if |H| stays above −3 dB over the tones (the bandwidth is above them) or is
    below it at the lowest tone."""
    db = 20 * np.log10(np.asarray(magnitude, dtype=float))
    below = np.flatnonzero(db < -20 * math.log10(math.sqrt(2.0)))
    if below.size == 0 or below[0] == 0:
        return math.nan
    i = below[0]
    lo, hi = np.log(omega_rad_s[i - 1]), np.log(omega_rad_s[i])
    target = -10 * math.log10(2.0)
    frac = (target - db[i - 1]) / (db[i] - db[i - 1])
    return float(math.exp(lo + frac * (hi - lo)))


# --------------------------------------------------------------------------- the runs


@dataclass(frozen=True)
class Measured:
    """One measured loop: its response and the time series it was estimated from."""

    loop: str  #: "low" or "force"
    high: str | None
    low: str
    response: FrequencyResponse
    t_s: np.ndarray
    input: np.ndarray
    output: np.ndarray
    status: str  #: the simulation's status ("completed" unless it diverged)
    bandwidth_rad_s: float  #: −3 dB bandwidth (low level); NaN for the force loop

    def to_dict(self) -> dict[str, Any]:
        r = self.response
        return {
            "name": r.name,
            "loop": self.loop,
            "high": self.high,
            "low": self.low,
            "input": r.input_name,
            "output": r.output_name,
            "unit": r.unit,
            "status": self.status,
            "n_averages": r.n_averages,
            "bandwidth_rad_s": None if math.isnan(self.bandwidth_rad_s) else self.bandwidth_rad_s,
            "peak_magnitude_db": float(np.max(r.magnitude_db)),
            "peak_omega_rad_s": float(r.omega_rad_s[int(np.argmax(r.magnitude_db))]),
            "frequency_hz": r.frequency_hz.tolist(),
            "omega_rad_s": r.omega_rad_s.tolist(),
            "magnitude": r.magnitude.tolist(),
            "magnitude_db": r.magnitude_db.tolist(),
            "phase_deg": r.phase_deg.tolist(),
            "coherence": r.coherence.tolist(),
        }


def _as_reference(motion: SumOfSines) -> Callable[[float], tuple[float, float]]:
    """A vectorised motion as the scalar reference t → (x2d, ẋ2d) a TrackingController calls."""

    def reference(t_s: float) -> tuple[float, float]:
        q, v = motion(np.array([t_s]))
        return float(q[0]), float(v[0])

    return reference


def _n_samples(duration_s: float, ts: float) -> int:
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and 0 < duration_s <= MAX_DURATION_S):
        raise ParameterError(f"duration {duration_s!r} s is invalid; it must be > 0 s and <= {MAX_DURATION_S:g} s")
    return int(round(duration_s / ts))


def measure_low_level(
    low: str,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    model_path: str | Path | None = None,
    sensors: SensorParams = SensorParams(),
    excitation: Excitation | None = None,
) -> Measured:
    """x2d → q of motion loop ``low`` on the MuJoCo plant, human detached (as Set1)."""
    from .control import make_controller
    from .model import load_model
    from .sim import simulate

    ts = sensors.sample_time_s
    exc = excitation or low_level_excitation(seed, ts)
    duration = DEFAULT_PERIODS * exc.period_s if duration_s is None else duration_s
    n = _n_samples(duration, ts)
    km = load_model(model_path, interface_stiffness_nm_rad=0.0)
    motion = exc.motion()
    ctrl = make_controller(None, low, km.hyd, reference=_as_reference(motion), sample_time_s=ts)
    res = simulate(
        km, ctrl, Hold(exc.offset), duration_s=n * ts, sensors=sensors, seed=seed, q0_rad=exc.offset, record_poses=False
    )
    tr = res.trajectory
    x = motion(tr["t_s"])[0]
    y = tr["q_rad"]
    f, h, coh, n_avg = estimate_response(x, y, ts, exc.period_samples, exc.bins)
    resp = FrequencyResponse(low, "x2d_rad", "q_rad", "rad/rad", f, h, coh, n_avg)
    return Measured(
        "low", None, low, resp, tr["t_s"], x, y, res.status, bandwidth_rad_s(resp.omega_rad_s, resp.magnitude)
    )


def measure_force_loop(
    high: str,
    low: str,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    model_path: str | Path | None = None,
    sensors: SensorParams = SensorParams(),
    excitation: Excitation | None = None,
) -> Measured:
    """q̇_h → F_hm of the cascade ``high`` + ``low`` on the MuJoCo plant, human attached, the
    force loop's α1 limited to the knee's range (as in Set2–4)."""
    from .control import make_controller
    from .model import load_model
    from .sim import simulate

    ts = sensors.sample_time_s
    exc = excitation or force_loop_excitation(seed, ts)
    duration = DEFAULT_PERIODS * exc.period_s if duration_s is None else duration_s
    n = _n_samples(duration, ts)
    km = load_model(model_path)
    lo, hi = km.q_range_rad
    ctrl = make_controller(high, low, km.hyd, sample_time_s=ts, alpha1_min_rad=lo, alpha1_max_rad=hi)
    motion = exc.motion()
    res = simulate(km, ctrl, motion, duration_s=n * ts, sensors=sensors, seed=seed, record_poses=False)
    tr = res.trajectory
    x = motion(tr["t_s"])[1]
    y = tr["f_hm"]
    f, h, coh, n_avg = estimate_response(x, y, ts, exc.period_samples, exc.bins)
    resp = FrequencyResponse(f"{high}_{low}", "qhdot_rad_s", "f_hm_nm", "N*m*s/rad", f, h, coh, n_avg)
    return Measured("force", high, low, resp, tr["t_s"], x, y, res.status, math.nan)


def measure(
    loop: str,
    lows: Sequence[str],
    highs: Sequence[str] = (),
    *,
    duration_s: float | None = None,
    seed: int = 0,
    model_path: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[Measured]:
    """Every requested loop: the low levels ``lows`` alone, or each of ``highs`` over each of
    ``lows``."""
    if loop not in LOOPS:
        raise ParameterError(f"unknown loop {loop!r}; valid: {', '.join(LOOPS)}")
    out = []
    if loop == "low":
        for low in lows:
            out.append(measure_low_level(low, duration_s=duration_s, seed=seed, model_path=model_path))
            if progress is not None:
                progress(low)
    else:
        for high in highs:
            for low in lows:
                out.append(measure_force_loop(high, low, duration_s=duration_s, seed=seed, model_path=model_path))
                if progress is not None:
                    progress(f"{high}_{low}")
    return out


# --------------------------------------------------------------------------- outputs


def write_outputs(out_dir: str | Path, measured: Sequence[Measured], meta: dict[str, Any]) -> dict[str, Any]:
    """freqresp.json, freqresp.csv, bode.png (if matplotlib is installed) and freqresp.rrd in
    ``out_dir``; returns the JSON payload (with ``outputs``)."""
    out = Path(out_dir)
    outputs = {"json": str(out / "freqresp.json"), "csv": str(out / "freqresp.csv"), "rrd": str(out / "freqresp.rrd")}
    _write_csv(out / "freqresp.csv", measured)
    _write_rrd(out / "freqresp.rrd", measured)
    if _write_bode(out / "bode.png", measured):
        outputs["bode_png"] = str(out / "bode.png")
    loop = measured[0].loop if measured else meta.get("loop")
    payload: dict[str, Any] = {
        "schema": "exo_mj.freqresp/1",
        **meta,
        "coherence_min": COHERENCE_MIN,
        "responses": [m.to_dict() for m in measured],
        "outputs": outputs,
    }
    if loop == "low":
        payload["paper_bandwidth_rad_s"] = PAPER_BANDWIDTH_RAD_S
        payload["bandwidth_rad_s"] = {
            m.low: (None if math.isnan(m.bandwidth_rad_s) else m.bandwidth_rad_s) for m in measured
        }
    from .record import write_result_json

    write_result_json(out / "freqresp.json", payload)
    return payload


_CSV_FIELDS = ("name", "frequency_hz", "omega_rad_s", "magnitude", "magnitude_db", "phase_deg", "coherence")


def _write_csv(path: Path, measured: Sequence[Measured]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(_CSV_FIELDS)
        for m in measured:
            r = m.response
            for row in zip(r.frequency_hz, r.omega_rad_s, r.magnitude, r.magnitude_db, r.phase_deg, r.coherence):
                w.writerow([r.name, *(repr(float(v)) for v in row)])


def _write_rrd(path: Path, measured: Sequence[Measured]) -> None:
    """Each run's input/output on the ``time`` timeline and its Bode data (dB, degrees,
    coherence) on the ``omega_mrad_s`` sequence timeline (ω in integer mrad/s)."""
    import rerun as rr

    from .record import _time_index

    rec = rr.RecordingStream("exo_mj_freqresp", recording_id=uuid.uuid4())
    rec.save(path)
    try:
        for m in measured:
            r = m.response
            base = f"freqresp/{r.name}"
            index = _time_index(m.t_s)
            for name, values in ((r.input_name, m.input), (r.output_name, m.output)):
                rec.send_columns(
                    f"{base}/time/{name}", indexes=[index], columns=rr.Scalars.columns(scalars=values), strict=True
                )
            omega = rr.TimeColumn("omega_mrad_s", sequence=np.round(r.omega_rad_s * 1e3).astype(np.int64))
            for name, values in (
                ("magnitude_db", r.magnitude_db),
                ("phase_deg", r.phase_deg),
                ("coherence", r.coherence),
            ):
                rec.send_columns(
                    f"{base}/bode/{name}", indexes=[omega], columns=rr.Scalars.columns(scalars=values), strict=True
                )
        rec.flush()
    finally:
        rec.disconnect()


def _write_bode(path: Path, measured: Sequence[Measured]) -> bool:
    """Magnitude, phase and coherence against ω; False (no file) without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, (ax_m, ax_p, ax_c) = plt.subplots(3, 1, figsize=(7.5, 8.5), sharex=True)
    low = bool(measured) and measured[0].loop == "low"
    for m in measured:
        r = m.response
        label = r.name.upper().replace("_", "+")
        if low and not math.isnan(m.bandwidth_rad_s):
            label += f" (−3 dB at {m.bandwidth_rad_s:.3g} rad/s)"
        (line,) = ax_m.semilogx(r.omega_rad_s, r.magnitude_db, "o-", ms=3, label=label)
        ax_p.semilogx(r.omega_rad_s, r.phase_deg, "o-", ms=3, color=line.get_color())
        ax_c.semilogx(r.omega_rad_s, r.coherence, "o-", ms=3, color=line.get_color())
    if low:
        ax_m.axhline(-10 * math.log10(2.0), color="grey", ls="--", lw=0.8)
        for ax in (ax_m, ax_p):
            ax.axvline(PAPER_BANDWIDTH_RAD_S, color="grey", ls=":", lw=0.8)
        ax_m.set_ylabel("|Q/X2d| [dB]")
        ax_m.set_title("Low level x2d → q, human detached (dotted: the paper's ≈ 20 rad/s)")
    else:
        ax_m.set_ylabel("|F_hm/q̇_h| [dB re 1 N·m·s/rad]")
        ax_m.set_title("Interaction impedance F_hm/q̇_h felt by the human")
    ax_p.set_ylabel("phase [deg]")
    ax_c.set_ylabel("coherence γ²")
    ax_c.axhline(COHERENCE_MIN, color="grey", ls="--", lw=0.8)
    ax_c.set_ylim(0, 1.05)
    ax_c.set_xlabel("ω [rad/s]")
    ax_m.legend(fontsize=8)
    for ax in (ax_m, ax_p, ax_c):
        ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def run_freqresp(
    loop: str,
    out_dir: str | Path,
    *,
    low: str | None = None,
    high: str | None = None,
    duration_s: float | None = None,
    seed: int = 0,
    model_path: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """What ``exo-mj freqresp`` does: measure (every low level, and for the force loop both
    high levels, unless ``low``/``high`` pick one) and write the outputs into ``out_dir``."""
    from .control.cascade import HIGH_LEVEL_NAMES, LOW_LEVEL_NAMES
    from .runner import prepare_out_dir

    if loop not in LOOPS:
        raise ParameterError(f"unknown loop {loop!r}; valid: {', '.join(LOOPS)}")
    if loop == "low" and high is not None:
        raise ParameterError(f"--high {high} applies to --loop force only; the low level runs without a force loop")
    shortest = (TRANSIENT_PERIODS + 2) * PERIOD_SAMPLES * SensorParams().sample_time_s
    if duration_s is not None and not duration_s >= shortest - 1e-9:
        raise ParameterError(
            f"duration {duration_s!r} s is too short; it must be >= {shortest:g} s "
            f"({TRANSIENT_PERIODS} transient + 2 averaged periods of the excitation)"
        )
    out = prepare_out_dir(out_dir)
    lows = LOW_LEVEL_NAMES if low is None else (low,)
    highs = HIGH_LEVEL_NAMES if high is None else (high,)
    measured = measure(
        loop,
        lows,
        highs if loop == "force" else (),
        duration_s=duration_s,
        seed=seed,
        model_path=model_path,
        progress=progress,
    )
    meta = {
        "loop": loop,
        "seed": seed,
        "duration_s": float(measured[0].t_s[-1] + (measured[0].t_s[1] - measured[0].t_s[0])),
        "model": _model_meta(model_path),
        "excitation": (low_level_excitation(seed) if loop == "low" else force_loop_excitation(seed)).describe(),
        "transient_periods": TRANSIENT_PERIODS,
    }
    return write_outputs(out, measured, meta)


def _model_meta(model_path: str | Path | None) -> dict[str, Any]:
    from .model import load_model

    km = load_model(model_path)
    return {"path": str(km.path), "sha256": km.sha256, "timestep_s": km.dt_s}
