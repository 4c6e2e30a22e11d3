"""Work-precision diagram of the physics step, and the memory of a long sweep.

For each physics step dt (MuJoCo's ``timestep``, set on a freshly loaded model in memory;
the model file is not touched), :func:`work_precision` measures

* the plant's error against a stiff reference: the MuJoCo plant driven open loop by
  :data:`VALVE_SEQUENCE` (it reverses the flow and intensifies chamber 2 above Ps), against
  scipy's Radau on the full-order Eq. 1 (:func:`exo_mj.hydraulics.eq1_rhs`, which the tests
  check against an independent transcription of the paper's equation), with the effects Eq. 1
  leaves out switched off in the plant (leakages, laminar region, spool dynamics) and the
  human detached: ``max_dp_frac_ps`` = max |ΔP1|, |ΔP2| over Ps, ``max_dq_rad`` = max |Δq|;
* ``table1_rel_change``: every Table 1 row's index ‖F_hm‖_nrms at this dt relative to the
  same row at the finest dt of the list, and ``table1_max_rel_change``, the largest of them;
* ``us_per_sim_s``: the wall time of the closed loop (Set3 FARC+C3, as ``exo-mj bench``
  runs it) per simulated second [µs/s], median over interleaved repeats.

The criterion for the default step (:func:`select_step`): the largest dt whose pressure
error stays below 1 % of Ps and whose Table 1 rows all stay within 0.5 % of the finest step.

:func:`sweep_peak_rss` runs a sweep with ``save_runs`` off in a fresh interpreter and reports
the peak resident memory of the parent and of the largest worker, to show that a long sweep's
memory does not grow with the number of runs.
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from .params import ParameterError, SensorParams

#: The steps of the diagram [s]: 1/16 ms to 2 ms by factors of 2, then 2.5, 5 and 10 ms, the
#: whole-number divisors of the 10 ms sample above 2 ms.
STEPS_S: tuple[float, ...] = (6.25e-5, 1.25e-4, 2.5e-4, 5e-4, 1e-3, 2e-3, 2.5e-3, 5e-3, 1e-2)
#: Pressure error bound of the criterion, as a fraction of Ps.
MAX_DP_FRAC_PS = 0.01
#: Table 1 bound of the criterion: every row within this fraction of the finest step.
MAX_TABLE1_REL_CHANGE = 0.005
#: Open-loop valve sequence (t_start [s], u): flow one way, reversed, small openings both ways,
#: a large opening, then closed; the reversal at 0.3 s drives chamber 2 above Ps
#: (intensification by the area ratio against the moving load), and the knee stays inside its
#: range (Eq. 1 has no end stops).  The same sequence as the plant's Radau test.
VALVE_SEQUENCE: tuple[tuple[float, float], ...] = (
    (0.0, 0.15),
    (0.3, -0.2),
    (0.6, 0.075),
    (0.9, -0.025),
    (1.2, 0.25),
    (1.5, 0.0),
)
VALVE_SEQUENCE_DURATION_S = 1.8
#: Plant edits for the comparison with Eq. 1 (what Eq. 1 leaves out).  :func:`_eq1_model` also
#: matches the spool to the areas (kq2 = kq1·A2/A1), so that the meter-in chamber does not
#: cavitate when gravity overruns the knee: Eq. 1 has no cavitation floor.
EQ1_OVERRIDES = {
    "hyd_leakage_m3_s_pa": 0.0,
    "hyd_null_leakage_m3_s_pa": 0.0,
    "hyd_laminar_dp_pa": 0.0,
    "hyd_spool_bandwidth_rad_s": 0.0,
}
_NOISELESS = SensorParams(force_noise_nm=0.0, pressure_noise_pa=0.0)


@dataclass(frozen=True)
class StepResult:
    """One point of the work-precision diagram (see the module docstring)."""

    dt_s: float  #: physics step [s]
    max_dp_frac_ps: float  #: max |ΔP|/Ps against Radau on Eq. 1 [-]; NaN if the plant diverged
    max_dq_rad: float  #: max |Δq| against Radau [rad]; NaN if the plant diverged
    table1_max_rel_change: float  #: largest |index/index(finest) − 1| over the rows [-]
    us_per_sim_s: float  #: closed-loop wall time per simulated second [µs/s]
    table1_rel_change: dict[str, float]  #: per row, the largest |change| over the seeds
    table1_nrms: dict[str, float]  #: per row, the index itself at the first seed [N·m·s/rad]
    status: str  #: "ok", or what failed (a run diverged)
    table1_seeds: tuple[int, ...] = (0,)  #: human seeds the Table 1 rows were run with
    #: per row, the signed change averaged over the seeds (a bias of the step, not one path's)
    table1_mean_rel_change: dict[str, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def model_with_step(dt_s: float, loader: Callable[[], Any]):
    """``loader()`` (a fresh, unshared :class:`~exo_mj.model.KneeExoModel`) with its MjModel's
    ``timestep`` set to ``dt_s``; the step must divide the 10 ms sample into whole steps."""
    from .plant import substeps_per_sample

    if not (isinstance(dt_s, float) and 0 < dt_s <= 0.01):
        raise ParameterError(f"physics step {dt_s!r} s must be a float in (0, 0.01] s")
    km = loader()
    km.model.opt.timestep = dt_s
    substeps_per_sample(km, _NOISELESS.sample_time_s)  # raises unless ts/dt is whole
    return km


class _ValveSequence:
    """Open-loop controller: the piecewise-constant u of :data:`VALVE_SEQUENCE`."""

    diagnostic_names: tuple[str, ...] = ()

    def reset(self, meas) -> None:
        pass

    def update(self, meas) -> float:
        return _u_at(meas.t_s)

    def diagnostics(self) -> dict[str, float]:
        return {}

    def config_dict(self) -> dict[str, Any]:
        return {"kind": "valve_sequence", "steps": list(VALVE_SEQUENCE)}


def _u_at(t_s: float) -> float:
    u = 0.0
    for t0, v in VALVE_SEQUENCE:
        if t_s >= t0 - 1e-12:
            u = v
    return u


def radau_reference(km, t_s: np.ndarray) -> np.ndarray:
    """Eq. 1 under :data:`VALVE_SEQUENCE` from the plant's start (knee at rest at 0 rad with
    the holding pressures), integrated by Radau piece by piece between the valve switches
    (rtol 1e-9; atol 1e-10 rad, 1e-9 rad/s, 1e-2 Pa), sampled at ``t_s``: rows q, q̇, P1, P2."""
    from .hydraulics import eq1_rhs, null_pressures

    hp, mech = km.hyd, km.mech
    y = np.array([0.0, 0.0, *null_pressures(0.0, hp)])
    breaks = [s[0] for s in VALVE_SEQUENCE] + [VALVE_SEQUENCE_DURATION_S]
    parts = []
    for (t0, t1), (_, u) in zip(zip(breaks[:-1], breaks[1:]), VALVE_SEQUENCE):
        sol = solve_ivp(
            eq1_rhs,
            (t0, t1),
            y,
            method="Radau",
            rtol=1e-9,
            atol=[1e-10, 1e-9, 1e-2, 1e-2],
            dense_output=True,
            args=(lambda _t, u=u: u, hp, mech.J_kgm2, mech.gravity_nm, mech.damping_nms),
        )
        sel = (t_s >= t0 - 1e-12) & (t_s < t1 - 1e-12)
        parts.append(sol.sol(t_s[sel]))
        y = sol.y[:, -1]
    return np.hstack(parts)


def eq1_reference(model_path: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, rows) of :func:`radau_reference` at the plant's samples, for :func:`plant_error`."""
    ts = _NOISELESS.sample_time_s
    t = np.arange(int(round(VALVE_SEQUENCE_DURATION_S / ts))) * ts
    return t, radau_reference(_eq1_model(model_path), t)


def plant_error(
    dt_s: float, reference: tuple[np.ndarray, np.ndarray] | None = None, model_path: str | Path | None = None
) -> tuple[float, float]:
    """(max |ΔP|/Ps, max |Δq| [rad]) of the plant at step ``dt_s`` against :func:`radau_reference`
    at the 10 ms samples; (NaN, NaN) if the plant diverges.  ``reference``: (t_s, rows) of an
    earlier call, to reuse (it does not depend on dt)."""
    from .sim import simulate

    km = model_with_step(dt_s, lambda: _eq1_model(model_path))
    res = simulate(
        km, _ValveSequence(), _hold(0.0), duration_s=VALVE_SEQUENCE_DURATION_S, sensors=_NOISELESS, settle_s=0.0
    )
    if res.status != "completed":
        return math.nan, math.nan
    tr = res.trajectory
    t, ref = reference if reference is not None else (tr["t_s"], radau_reference(km, tr["t_s"]))
    if not np.array_equal(t, tr["t_s"]):
        raise ValueError("reference sampled at other times than the run")
    ps = km.hyd.supply_pressure_pa
    dp = max(np.max(np.abs(ref[2] - tr["p1_pa"])), np.max(np.abs(ref[3] - tr["p2_pa"]))) / ps
    return float(dp), float(np.max(np.abs(ref[0] - tr["q_rad"])))


def _eq1_model(model_path: str | Path | None):
    """The plant as Eq. 1 models it: human detached, :data:`EQ1_OVERRIDES` applied, an
    area-matched spool."""
    from .model import load_model

    hyd = load_model(model_path).hyd
    matched = {"hyd_flow_gain_2": hyd.flow_gain_1 * hyd.area_2_m2 / hyd.area_1_m2}
    return load_model(model_path, interface_stiffness_nm_rad=0.0, hyd_overrides={**EQ1_OVERRIDES, **matched})


def _hold(q_rad: float):
    from .human import Hold

    return Hold(q_rad)


def table1_indices(
    dt_s: float,
    duration_s: float | None = None,
    seed: int = 0,
    q0_offset_rad: float = 0.0,
    model_path: str | Path | None = None,
) -> tuple[dict[str, float], str]:
    """Every Table 1 row's ‖F_hm‖_nrms at step ``dt_s`` (rows run one after the other, as
    :mod:`exo_mj.table1` configures them; no outputs written), and "ok" or the first failure.
    ``q0_offset_rad``: start the knee this far from the human's q_h(0) (0: the rows' start)."""
    from .experiments import TABLE1, build_experiment, configure
    from .metrics import run_metrics
    from .sim import simulate

    out, status = {}, "ok"
    for row in TABLE1:
        cfg = configure(
            row.experiment, high=row.high, low=row.low, payload_kg=row.payload_kg, duration_s=duration_s, seed=seed
        )
        built: dict[str, Any] = {}

        def loader(cfg=cfg, built=built):
            km, built["controller"], built["human"] = build_experiment(cfg, model_path=model_path)
            return km

        km = model_with_step(dt_s, loader)
        human = built["human"]
        q0 = None if q0_offset_rad == 0.0 else float(human(np.zeros(1))[0][0]) + q0_offset_rad
        res = simulate(km, built["controller"], human, duration_s=cfg.duration_s, seed=cfg.seed, q0_rad=q0)
        out[row.key] = run_metrics(res.trajectory, km.hyd.valve_limit)["f_hm_nrms"]
        if res.status != "completed" and status == "ok":
            status = f"{row.key}: {res.status}: {res.message}"
    return out, status


#: Start-angle perturbations of :func:`table1_floor` [rad]: far below anything physical (the
#: encoder resolves 1.5e-3 rad), so the change they cause is the runs' own sensitivity.
FLOOR_OFFSETS_RAD = (1e-9, -1e-9)


def table1_floor(
    dt_s: float,
    duration_s: float | None = None,
    seed: int = 0,
    reference: dict[str, float] | None = None,
    model_path: str | Path | None = None,
) -> float:
    """The largest relative change of any Table 1 row at the *same* step ``dt_s`` when the
    knee starts ±1 nrad away from q_h(0) (:data:`FLOOR_OFFSETS_RAD`).

    The closed loop samples a quantised encoder and noisy sensors, so a perturbation of any
    size eventually flips an encoder count and the run takes another (equally valid) path;
    the index then moves by an amount that has nothing to do with the step.  A change of
    the step below this floor cannot be told from it.  ``reference``: the unperturbed
    indices at ``dt_s`` if already computed."""
    ref = reference if reference is not None else table1_indices(dt_s, duration_s, seed, model_path=model_path)[0]
    worst = 0.0
    for off in FLOOR_OFFSETS_RAD:
        got, _ = table1_indices(dt_s, duration_s, seed, q0_offset_rad=off, model_path=model_path)
        worst = max(worst, max(abs(got[k] / ref[k] - 1.0) for k in ref))
    return worst


def closed_loop_cost(
    steps_s: Sequence[float], seconds: float = 2.0, repeats: int = 5, model_path: str | Path | None = None
) -> dict[float, float]:
    """Wall time of the closed loop (Set3 FARC+C3, no poses) per simulated second [µs/s] at
    each step: after one untimed pass, ``repeats`` rounds that run every step once, in turn
    (a shared machine's speed drifts; interleaving spreads that drift evenly), median."""
    from .control import make_controller
    from .experiments import configure, human_motion
    from .model import load_model
    from .sim import simulate

    cfg = configure("set3", duration_s=seconds)
    human = human_motion(cfg.seed, seconds)
    models = {dt: model_with_step(float(dt), lambda: load_model(model_path)) for dt in steps_s}

    def run(dt: float) -> float:
        km = models[dt]
        ctrl = make_controller("farc", "c3", km.hyd)
        t0 = time.perf_counter()
        simulate(km, ctrl, human, duration_s=seconds, record_poses=False)
        return time.perf_counter() - t0

    for dt in steps_s:
        run(dt)
    times: dict[float, list[float]] = {dt: [] for dt in steps_s}
    for _ in range(repeats):
        for dt in steps_s:
            times[dt].append(run(dt))
    return {dt: statistics.median(v) / seconds * 1e6 for dt, v in times.items()}


def work_precision(
    steps_s: Sequence[float] = STEPS_S,
    *,
    table1_duration_s: float | None = None,
    seed: int = 0,
    cost_seconds: float = 2.0,
    cost_repeats: int = 5,
    model_path: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    seeds: Sequence[int] | None = None,
) -> list[StepResult]:
    """The diagram's points, finest step first (see the module docstring).  The Table 1
    reference is the finest step of ``steps_s``; ``table1_duration_s`` None = 40 s per row.

    ``seeds``: run the Table 1 rows with each of these human seeds (None = ``(seed,)``) and
    compare each seed with itself at the finest step: ``table1_max_rel_change`` is then the
    largest change over rows *and* seeds, and ``table1_mean_rel_change`` the per-row change
    averaged over the seeds.  One seed is one path of a loop with quantised, noisy sensors;
    several show whether a step's change is a bias or that path's luck."""
    steps = sorted(float(s) for s in steps_s)
    if not steps:
        raise ParameterError("work_precision needs at least one step")
    seed_list = (int(seed),) if seeds is None else tuple(int(x) for x in seeds)
    if not seed_list or len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
        raise ParameterError(f"seeds = {seeds!r} must be distinct whole numbers >= 0, at least one")
    say = progress or (lambda _m: None)
    reference = None
    errors = {}
    for dt in steps:
        if reference is None:
            reference = eq1_reference(model_path)
        errors[dt] = plant_error(dt, reference, model_path)
        say(f"plant error at dt = {dt * 1e3:g} ms: {errors[dt][0]:.3g} Ps, {errors[dt][1]:.3g} rad")
    indices: dict[float, dict[int, dict[str, float]]] = {dt: {} for dt in steps}
    statuses: dict[float, str] = {}
    for dt in steps:
        for sd in seed_list:
            indices[dt][sd], st = table1_indices(dt, table1_duration_s, sd, model_path=model_path)
            if dt not in statuses or statuses[dt] == "ok":
                statuses[dt] = st if len(seed_list) == 1 or st == "ok" else f"seed {sd}: {st}"
        say(f"table 1 at dt = {dt * 1e3:g} ms: {statuses[dt]}")
    cost = closed_loop_cost(steps, cost_seconds, cost_repeats, model_path)
    finest = indices[steps[0]]
    out = []
    for dt in steps:
        signed = {k: [indices[dt][sd][k] / finest[sd][k] - 1.0 for sd in seed_list] for k in indices[dt][seed_list[0]]}
        rel = {k: max(abs(c) for c in v) for k, v in signed.items()}
        mean = {k: sum(v) / len(v) for k, v in signed.items()}
        worst = max(rel.values()) if all(math.isfinite(v) for v in rel.values()) else math.nan
        dp, dq = errors[dt]
        status = statuses[dt] if math.isfinite(dp) else f"valve-sequence run diverged; {statuses[dt]}"
        out.append(StepResult(dt, dp, dq, worst, cost[dt], rel, indices[dt][seed_list[0]], status, seed_list, mean))
    return out


def select_step(results: Sequence[StepResult]) -> float:
    """The largest step with max |ΔP| < 1 % Ps and every Table 1 row within 0.5 % of the finest
    step (NaN if none)."""
    ok = [
        r.dt_s
        for r in results
        if r.status == "ok" and r.max_dp_frac_ps < MAX_DP_FRAC_PS and r.table1_max_rel_change <= MAX_TABLE1_REL_CHANGE
    ]
    return max(ok) if ok else math.nan


def table_lines(results: Sequence[StepResult]) -> list[str]:
    """A Markdown table of the diagram's points."""
    lines = [
        "| dt [ms] | max \\|ΔP\\|/Ps | max \\|Δq\\| [rad] | Table 1 max rel. change | Table 1 max \\|seed-mean change\\| "
        "| closed loop [µs/sim s] | status |",
        "|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        mean = r.table1_mean_rel_change or {}
        worst_mean = max((abs(v) for v in mean.values()), default=math.nan)
        lines.append(
            f"| {r.dt_s * 1e3:g} | {r.max_dp_frac_ps:.2e} | {r.max_dq_rad:.2e} | {r.table1_max_rel_change:.2e} "
            f"| {worst_mean:.2e} | {r.us_per_sim_s:.4g} | {r.status} |"
        )
    return lines


def plot(results: Sequence[StepResult], path: str | Path, table1_floor_rel: float | None = None) -> bool:
    """The work-precision diagram: errors against closed-loop cost, both logarithmic, each
    point labelled with its step, the criterion's bounds dashed and, if given, the Table 1
    sensitivity floor (:func:`table1_floor`) dotted.  The finest step, the Table 1
    reference, has no Table 1 point.  False (no file) without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker
    except ImportError:
        return False
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    cost = [r.us_per_sim_s for r in results]
    (p_line,) = ax.loglog(cost, [r.max_dp_frac_ps for r in results], "o-", label="max |ΔP|/Ps vs Radau (Eq. 1)")
    ax.axhline(MAX_DP_FRAC_PS, color=p_line.get_color(), ls="--", lw=0.8)
    rest = results[1:]
    (t_line,) = ax.loglog(
        [r.us_per_sim_s for r in rest],
        [r.table1_max_rel_change for r in rest],
        "s-",
        label=f"Table 1: largest row change vs {results[0].dt_s * 1e3:g} ms",
    )
    ax.axhline(MAX_TABLE1_REL_CHANGE, color=t_line.get_color(), ls="--", lw=0.8)
    if table1_floor_rel is not None and table1_floor_rel > 0:
        ax.axhline(table1_floor_rel, color=t_line.get_color(), ls=":", lw=1.0, label="Table 1: 1 nrad start change")
    for r in results:
        ax.annotate(
            f"{r.dt_s * 1e3:g} ms",
            (r.us_per_sim_s, r.max_dp_frac_ps),
            textcoords="offset points",
            xytext=(4, 4),
            fontsize=7,
        )
    chosen = select_step(results)
    title = "Work-precision of the physics step (dashed: the criterion's bounds)"
    if math.isfinite(chosen):
        title += f"\nlargest step meeting both: {chosen * 1e3:g} ms"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("closed-loop cost [µs of wall time per simulated s] (Set3 FARC+C3)")
    ax.set_ylabel("error [-]")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------- memory

_SWEEP_MEMORY = """
import json, resource, sys, tempfile
from exo_mj.sweep import parse_sweep, run_sweep
n, d, w = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
cfg = parse_sweep({{"sweep": {{"experiment": "set3", "duration_s": d, "save_runs": False}},
                   "grid": {{"human_seed": list(range(n))}}}}, source="sweep_peak_rss")
with tempfile.TemporaryDirectory() as out:
    res = run_sweep(cfg, out, workers=w, log=None)
kib = lambda who: resource.getrusage(who).ru_maxrss  # Linux: KiB
print(json.dumps([res.recorded, res.failed, kib(resource.RUSAGE_SELF), kib(resource.RUSAGE_CHILDREN)]))
"""


def sweep_peak_rss(n_runs: int, duration_s: float = 1.0, workers: int = 2) -> dict[str, float | int]:
    """Peak resident memory [MiB] of a sweep of ``n_runs`` Set3 runs of ``duration_s`` with
    ``save_runs`` off on ``workers`` local processes, run in a fresh interpreter: the parent's
    peak and the largest worker's peak (``getrusage(RUSAGE_CHILDREN)`` is the largest peak of
    the waited-for children), and the wall time [s]."""
    if not (isinstance(n_runs, int) and n_runs >= 1):
        raise ParameterError(f"n_runs = {n_runs!r} must be a whole number >= 1")
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-c", _SWEEP_MEMORY.format(), str(n_runs), str(float(duration_s)), str(workers)],
        capture_output=True,
        text=True,
        check=True,
    )
    rows, failed, parent_kib, child_kib = json.loads(res.stdout.strip().splitlines()[-1])
    return {
        "runs": rows,
        "failed": failed,
        "run_duration_s": float(duration_s),
        "workers": workers,
        "parent_peak_rss_mib": parent_kib / 1024,
        "worker_peak_rss_mib": child_kib / 1024,
        "wall_s": time.perf_counter() - t0,
    }
