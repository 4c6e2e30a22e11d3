"""Speed of the plant, measured in one process on one model so ratios are meaningful.

* raw: ``mj_step(nstep=N)`` on the same model with no hydraulic callbacks installed
  (MuJoCo then applies zero user forces): the floor any plugin is compared with;
* plant: the same call with the Python hydraulic plugin installed, valve held open;
* fast plant: the same with the native plugin (exo_mj.fastpath, numba), if numba is installed;
* closed loop: the full loop of exo_mj.sim (FARC+C3 at 100 Hz, sensors, recording) as a
  user gets it: the native plugin and the fused native controller if numba loads, else the
  Python plugin and the fused Python controller (``closed_loop_py_us_per_step``: the
  readable path, Python plugin and generic controller); with numba each sample's work but
  the physics runs as one compiled call (:mod:`exo_mj.tick`), and
  ``closed_loop_readable_vs_raw`` is the same loop on the readable loop of exo_mj.sim;
* the same closed loop with the generic (Python) composition of the cascade instead of the
  fused native one (``closed_loop_generic_controller_vs_raw``);
* recording overhead: the closed loop recording poses for the 3D view against not recording
  them (the per-tick trajectory is the loop's output and is always recorded);
* start-up: a fresh interpreter importing what a run needs, plus loading the native plugin
  callbacks, the native controller and the compiled tick from numba's on-disk cache (``startup_s``;
  ``startup_python_s`` without the native path) or, with an empty cache, compiling them
  (``startup_cold_s``, a first run);
* memory (with the start-up measurements): peak resident memory of a fresh process before
  and after a 40 s closed-loop run, and the size of its trajectory;
* work-precision (``precision=True``, :func:`work_precision_fields`): for each physics step of
  :data:`exo_mj.precision.STEPS_S`, the plant's error against Radau on Eq. 1, the largest change
  of a Table 1 row against the finest step, and the closed loop's cost (:mod:`exo_mj.precision`);
* Monte Carlo estimate (:func:`monte_carlo_estimate`): the cost of one 40 s Set3 run as a
  sweep worker makes it, and from it and the 2-worker speed-up the minutes for 10,000 runs
  on two local workers (``mc_minutes_10k_2_workers``, with the sweep);
* sweep throughput: :func:`sweep_throughput`, steady-state runs/s with 1 and 2 worker
  processes, alternating pool sizes over ``sweep_repeats`` sweeps; the speed-up is the
  median of the per-repeat ratios.  The sweep always uses the embedded model
  (``model_path`` applies to the other measurements).

What the closed-loop runs include: everything :func:`exo_mj.sim.simulate` does, from
building the controller to returning the trajectory, the settling pre-roll
(:data:`exo_mj.sim.SETTLE_S`) included; they are compared with the other variants per physics
step actually taken.  Not included: loading the model and
building the human motion (done once, as a sweep worker does), and, because ``simulate``
reuses the model's MjData, building an MjData (which a single ``exo-mj run`` pays once, a
small fraction of a microsecond per physics step of a 2 s run).

The machines are shared and their speed drifts over seconds, so a ratio
of two numbers measured seconds apart is mostly noise.  Every repeat therefore runs each
variant once, in turn, on ``seconds`` of simulated time (a fraction of a second of wall time
for the native variants, which run back to back); each ratio is computed *within* a repeat,
from runs a few tens of milliseconds apart, and the reported ratio is the median over the
``repeats`` repeats.  The µs/step figures are medians too; the spread of the closed-loop ratio
over the repeats is reported as its quartiles (``closed_loop_vs_raw_q1``/``_q3``).
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco

from .experiments import build_experiment, configure, human_motion
from .jit import native_usable
from .model import load_model, make_plugin
from .parallel import LocalExecutor
from .sim import SETTLE_S, initial_state, simulate
from .sweep import SweepConfig, parse_sweep, run_sweep

_STARTUP_PYTHON = "import exo_mj.sim, exo_mj.control"
_STARTUP_FAST = (
    _STARTUP_PYTHON
    + "; import exo_mj.fastpath as f; f.warm_up(); import exo_mj.control.native as c; c.warm_up()"
    + "; import exo_mj.tick as tk; tk.compiled_tick()"
)


def _interleaved_times(variants: dict[str, Callable[[], None]], repeats: int) -> dict[str, list[float]]:
    """Wall times [s] of each variant; each repeat runs every variant once, in turn."""
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def startup_seconds(statement: str, repeats: int = 3, env: dict[str, str] | None = None) -> float:
    """Median wall time [s] of ``statement`` in a fresh interpreter (imports included)."""
    code = f"import time; t = time.perf_counter(); {statement}; print(time.perf_counter() - t)"
    out = []
    for _ in range(repeats):
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
        out.append(float(res.stdout.strip().splitlines()[-1]))
    return statistics.median(out)


_MEMORY = """
import json, resource
from exo_mj.control import make_controller
from exo_mj.experiments import human_motion
from exo_mj.model import load_model
from exo_mj.sim import simulate
rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB -> MiB
km = load_model(); ctrl = make_controller("farc", "c3", km.hyd); human = human_motion(0, {d})
before = rss()
tr = simulate(km, ctrl, human, duration_s={d}).trajectory
arrays = [*tr.columns.values(), tr.body_pos_m, tr.body_quat, tr.site_pos_m]
print(json.dumps([before, rss(), sum(a.nbytes for a in arrays) / 2**20]))
"""


def memory_mib(duration_s: float = 40.0) -> dict[str, float]:
    """Peak resident memory [MiB] of a fresh process before and after one closed-loop run of
    ``duration_s`` (Set3 FARC+C3, poses recorded), and the size of its trajectory [MiB]."""
    res = subprocess.run(
        [sys.executable, "-c", _MEMORY.format(d=float(duration_s))], capture_output=True, text=True, check=True
    )
    before, after, traj = json.loads(res.stdout.strip().splitlines()[-1])
    return {
        "memory_run_duration_s": duration_s,
        "peak_rss_before_run_mib": before,
        "peak_rss_after_run_mib": after,
        "trajectory_mib": traj,
        "trajectory_kib_per_simulated_s": traj * 1024 / duration_s,
    }


def cold_startup_seconds() -> float:
    """Start-up of the native path with an empty numba cache: a first run, compiling everything."""
    with tempfile.TemporaryDirectory(prefix="exo_mj_numba_cache_") as cache:
        return startup_seconds(_STARTUP_FAST, 1, env={**os.environ, "NUMBA_CACHE_DIR": cache})


# --------------------------------------------------------------------------- sweep throughput


#: Runs and duration of the Monte Carlo study that ``mc_minutes_10k_2_workers`` estimates.
MC_RUNS, MC_RUN_DURATION_S = 10_000, 40.0


def monte_carlo_estimate(speedup_2_workers: float, model_path=None, repeats: int = 3) -> dict[str, float]:
    """Per-run cost of one 40 s Set3 FARC+C3 run as a sweep worker makes it (controller and
    human built, no poses; the model loaded once), the median of ``repeats`` runs after one
    warm-up [s], and from it the wall time of :data:`MC_RUNS` such runs on two local workers,
    mc_minutes_10k_2_workers = MC_RUNS · per-run cost / (2-worker speed-up · 60 s/min); NaN
    without a measured speed-up."""
    cfg = configure("set3", duration_s=MC_RUN_DURATION_S)
    costs = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        km, controller, human = build_experiment(cfg, model_path=model_path, shared_model=True)
        simulate(km, controller, human, duration_s=MC_RUN_DURATION_S, record_poses=False)
        costs.append(time.perf_counter() - t0)
    per_run = statistics.median(costs[1:])
    return {
        "mc_run_s": per_run,
        "mc_minutes_10k_2_workers": MC_RUNS * per_run / (speedup_2_workers * 60.0),
    }


def _warm_worker(duration_s: float) -> float:
    """Worker warm-up: import, load the model, compile/load the native plugin, simulate briefly."""
    t0 = time.perf_counter()
    cfg = configure("set3", duration_s=duration_s)
    km, controller, human = build_experiment(cfg)
    simulate(km, controller, human, duration_s=duration_s, record_poses=False)
    return time.perf_counter() - t0


@dataclass
class Throughput:
    """What :func:`sweep_throughput` measured for one pool size."""

    workers: int
    runs_per_s: list[float]  #: steady-state rate of each repeat [runs/s]
    startup_s: float  #: pool start-up + warm-up [s], paid once per sweep
    shutdown_s: float  #: pool shutdown [s], paid once per sweep


def sweep_throughput(
    n_runs: int, duration_s: float, workers: Sequence[int] = (1, 2), repeats: int = 1
) -> dict[int, Throughput]:
    """Steady-state runs per second of a Set3 FARC+C3 sweep over ``n_runs`` human seeds.

    One process pool per entry of ``workers`` is started and every worker warmed up first
    (imports, model, native plugin from numba's cache).  Then, ``repeats`` times, a sweep of
    ``n_runs`` new human seeds runs on each pool in turn, so that the pool sizes are compared
    seconds apart on a machine whose speed drifts.  Each run_sweep is timed from its call to
    the moment its last row is recorded — what a sweep of many runs sees per run.  The fixed
    costs are left out of the rate and reported instead: pool start-up + warm-up, and the
    pool's shutdown at the end (the workers' interpreters exiting), both paid once per sweep.
    """

    def config(repeat: int) -> SweepConfig:
        # New human seeds every repeat: the workers' model and motion caches see what a real
        # sweep of distinct runs sees, not their own previous runs.
        seeds = list(range(repeat * n_runs, (repeat + 1) * n_runs))
        return parse_sweep(
            {"sweep": {"experiment": "set3", "duration_s": float(duration_s)}, "grid": {"human_seed": seeds}},
            source="sweep_throughput",
        )

    pools: dict[int, LocalExecutor] = {}
    out: dict[int, Throughput] = {}
    try:
        for w in dict.fromkeys(workers):  # each pool size once
            t0 = time.perf_counter()
            pools[w] = ex = LocalExecutor(w)
            # As many concurrent warm-ups as workers, so that every worker process is started.
            for fut in [ex.submit(_warm_worker, 0.5) for _ in range(ex.workers)]:
                fut.result()
            out[w] = Throughput(w, [], time.perf_counter() - t0, math.nan)
        for r in range(repeats):
            cfg = config(r)
            for w, ex in pools.items():
                out[w].runs_per_s.append(_timed_sweep(cfg, ex, n_runs))
    finally:
        for w, ex in pools.items():
            t0 = time.perf_counter()
            ex.close()
            if w in out:
                out[w].shutdown_s = time.perf_counter() - t0
    return out


class _KeepOpen:
    """An executor that run_sweep may close without closing the pool under it (reused)."""

    def __init__(self, ex: LocalExecutor) -> None:
        self._ex = ex

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ex, name)

    def close(self, *, cancel: bool = False) -> None:
        if cancel:
            self._ex.close(cancel=True)


def _timed_sweep(cfg: SweepConfig, ex: LocalExecutor, n_runs: int) -> float:
    """runs/s of one run_sweep of ``cfg`` on ``ex``, to the moment its last row is recorded."""
    recorded: list[float] = []  # when each line was logged (one per recorded row, after the first)
    with tempfile.TemporaryDirectory(prefix="exo_mj_sweep_bench_") as d:
        t0 = time.perf_counter()
        res = run_sweep(cfg, d, executor=_KeepOpen(ex), log=lambda _line: recorded.append(time.perf_counter()))
    if res.recorded != n_runs or res.failed:
        raise RuntimeError(f"throughput sweep did not complete: {res.recorded}/{n_runs} rows, {res.failed} failed")
    return n_runs / (recorded[-1] - t0)


def _sweep(n_runs: int, duration_s: float, repeats: int) -> dict[str, float | int | str]:
    """Steady-state sweep throughput [runs/s] with 1 and 2 workers (medians over ``repeats``
    alternating sweeps), the speed-up (median of the per-repeat ratios) and the 2-worker
    pool's start-up and shutdown [s] (see :func:`sweep_throughput`)."""
    res = sweep_throughput(n_runs, duration_s, (1, 2), repeats)
    one, two = res[1].runs_per_s, res[2].runs_per_s
    return {
        "sweep_runs": n_runs,
        "sweep_run_duration_s": duration_s,
        "sweep_repeats": repeats,
        "sweep_runs_per_s_1_worker": statistics.median(one),
        "sweep_runs_per_s_2_workers": statistics.median(two),
        "sweep_pool_startup_s": res[2].startup_s,
        "sweep_pool_shutdown_s": res[2].shutdown_s,
        "sweep_speedup_2_workers": statistics.median(b / a for a, b in zip(one, two)),
        "sweep_note": "ok",
    }


def run_bench(
    model_path=None,
    seconds: float = 2.0,
    repeats: int = 15,
    *,
    startup: bool = True,
    sweep_runs: int = 16,
    sweep_duration_s: float = 3.0,
    sweep_repeats: int = 7,
    precision: bool = False,
    precision_duration_s: float | None = None,
    precision_seeds: int = 1,
) -> dict[str, Any]:
    """Measure the plant and the loop (see the module docstring).

    ``startup=False`` skips the fresh-interpreter start-up timing, ``sweep_runs=0`` the sweep
    and the Monte Carlo estimate built on its speed-up;
    each sweep run simulates ``sweep_duration_s`` (Set3 FARC+C3, a different human seed each).
    ``precision=True`` adds the work-precision diagram (:func:`work_precision_fields`), its
    Table 1 rows ``precision_duration_s`` long (None: the rows' own 40 s), run with the human
    seeds 0 … ``precision_seeds`` − 1.
    """
    from .control import make_controller

    km = load_model(model_path)
    m = km.model
    d = mujoco.MjData(m)
    steps = int(round(seconds / km.dt_s))
    # The closed loop also steps through the settling pre-roll: per-step figures and ratios
    # divide each variant's time by the physics steps it takes.
    closed_steps = int(round((seconds + SETTLE_S) / km.dt_s))
    fast = native_usable()

    def raw():
        initial_state(km, d, 0.3, 0.3)
        mujoco.mj_step(m, d, nstep=steps)

    def plant(fast_plugin: bool):
        def run():
            initial_state(km, d, 0.3, 0.3)
            d.ctrl[km.plugin_ids.cylinder] = 0.05
            with make_plugin(m, d, km.hyd, km.plugin_ids, fast=fast_plugin):
                mujoco.mj_step(m, d, nstep=steps)

        return run

    cfg = configure("set3", duration_s=seconds)
    human = human_motion(cfg.seed, seconds)

    def closed(fast_plugin: bool, record_poses: bool, fused: bool = True, tick: bool | None = None):
        def run():
            # fused: the default controller path (native if numba loads, else Python);
            # fused=False: the generic composition of the components' step methods;
            # tick: the compiled tick if it supports the loop (None) or the readable loop (False).
            ctrl = make_controller("farc", "c3", km.hyd, fused=fused)
            simulate(
                km,
                ctrl,
                human,
                duration_s=seconds,
                record_poses=record_poses,
                native_plugin=fast_plugin,
                native_tick=tick,
            )

        return run

    # The variants compared with raw run right after it (the slow Python plugin ones last).
    variants: dict[str, Callable[[], None]] = {"raw": raw}
    if fast:
        variants["fast_plant"] = plant(True)
    variants |= {
        "closed": closed(fast, True),
        "closed_nopose": closed(fast, False),
        "closed_readable": closed(fast, True, tick=False),
        "closed_generic": closed(fast, True, fused=False),
        "plant": plant(False),
        "closed_python": closed(False, True, fused=False),
    }
    # One untimed pass: compile or load the native callbacks, warm caches.
    for fn in variants.values():
        fn()
    times = _interleaved_times(variants, repeats)
    n_steps = {k: closed_steps if k.startswith("closed") else steps for k in times}
    per_step = {k: [t / n_steps[k] for t in v] for k, v in times.items()}
    us = {k: statistics.median(v) * 1e6 for k, v in per_step.items()}

    def ratio(num: str, den: str) -> float:
        """Median over repeats of the within-repeat ratio num/den, per physics step."""
        return statistics.median(a / b for a, b in zip(per_step[num], per_step[den]))

    raw_us, plant_us, closed_us = us["raw"], us["plant"], us["closed"]
    fast_us = us.get("fast_plant", math.nan)
    loop_ratios = sorted(a / b for a, b in zip(per_step["closed"], per_step["raw"]))
    q1, _, q3 = statistics.quantiles(loop_ratios, n=4) if repeats >= 2 else (math.nan,) * 3

    out: dict[str, float | int | str] = {
        "physics_steps_per_run": steps,
        "closed_loop_physics_steps_per_run": closed_steps,
        "timestep_s": km.dt_s,
        "plugin": "native (numba cfunc)" if fast else "python (numba not installed or not loading)",
        "controller": make_controller("farc", "c3", km.hyd).update_path,
        "raw_us_per_step": raw_us,
        "plant_us_per_step": plant_us,
        "fast_plant_us_per_step": fast_us,
        "closed_loop_us_per_step": closed_us,
        "closed_loop_py_us_per_step": us["closed_python"],
        "plant_vs_raw": ratio("plant", "raw"),
        "fast_plant_vs_raw": ratio("fast_plant", "raw") if fast else math.nan,
        "closed_loop_vs_raw": ratio("closed", "raw"),
        "closed_loop_vs_raw_q1": q1,
        "closed_loop_vs_raw_q3": q3,
        "closed_loop_tick": "compiled (exo_mj.tick)" if fast else "readable (numba not installed or not loading)",
        "closed_loop_readable_vs_raw": ratio("closed_readable", "raw"),
        "closed_loop_vs_plant": ratio("closed", "fast_plant" if fast else "plant"),
        "closed_loop_generic_controller_vs_raw": ratio("closed_generic", "raw"),
        "repeats": repeats,
        "recording_overhead": ratio("closed", "closed_nopose") - 1.0,
        "realtime_factor_closed_loop": 1e6 * km.dt_s / closed_us if closed_us > 0 else math.nan,
    }
    if startup:
        out["startup_python_s"] = startup_seconds(_STARTUP_PYTHON, 3)
        out["startup_s"] = startup_seconds(_STARTUP_FAST, 3) if fast else out["startup_python_s"]
        out["startup_fast_extra_s"] = out["startup_s"] - out["startup_python_s"]
        out["startup_cold_s"] = cold_startup_seconds() if fast else out["startup_python_s"]
    if startup:
        out |= memory_mib()
    if sweep_runs > 0:
        out |= _sweep(sweep_runs, sweep_duration_s, sweep_repeats)
        out |= monte_carlo_estimate(out["sweep_speedup_2_workers"], model_path)
    if precision:
        out |= work_precision_fields(model_path, precision_duration_s, seeds=tuple(range(precision_seeds)))
    return out


def work_precision_fields(
    model_path=None,
    table1_duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    steps_s: Sequence[float] | None = None,
    seeds: Sequence[int] = (0,),
) -> dict[str, Any]:
    """The work-precision diagram as bench fields: ``work_precision``, a list (finest step
    first) of {dt_s, max_dp_frac_ps, max_dq_rad, table1_max_rel_change, us_per_sim_s, ...};
    ``work_precision_selected_dt_s``, the largest step meeting the criterion of
    :func:`exo_mj.precision.select_step`; ``work_precision_table1_floor``, the Table 1 change
    that a 1 nrad change of the start angle causes at the finest step
    (:func:`exo_mj.precision.table1_floor`), below which a step's change means nothing.
    ``steps_s``: None = :data:`exo_mj.precision.STEPS_S`; ``seeds``: the human seeds of the
    Table 1 rows (:func:`exo_mj.precision.work_precision`; the floor uses the first)."""
    from . import precision

    res = precision.work_precision(
        precision.STEPS_S if steps_s is None else steps_s,
        table1_duration_s=table1_duration_s,
        model_path=model_path,
        progress=progress,
        seeds=seeds,
    )
    finest = res[0]
    floor = precision.table1_floor(
        finest.dt_s, table1_duration_s, seed=finest.table1_seeds[0], reference=finest.table1_nrms, model_path=model_path
    )
    return {
        "work_precision": [r.to_dict() for r in res],
        "work_precision_selected_dt_s": precision.select_step(res),
        "work_precision_table1_floor": floor,
        "work_precision_table1_duration_s": 40.0 if table1_duration_s is None else float(table1_duration_s),
        "work_precision_table1_seeds": list(finest.table1_seeds),
    }


#: The speed targets the project holds: (key, comparison, bound, what).
TARGETS: tuple[tuple[str, str, float, str], ...] = (
    ("closed_loop_vs_raw", "<=", 1.3, "closed loop vs raw mj_step"),
    ("sweep_speedup_2_workers", ">=", 1.8, "sweep speed-up with 2 workers"),
    ("recording_overhead", "<=", 0.10, "recording overhead (fraction)"),
    ("mc_minutes_10k_2_workers", "<=", 10.0, "10,000 Set3 runs of 40 s on 2 workers [min]"),
)


def target_lines(out: dict[str, float | int | str]) -> list[str]:
    """One line per target measured in ``out``: value, bound and whether it is met."""
    lines = []
    for key, op, bound, what in TARGETS:
        v = out.get(key)
        if not isinstance(v, float) or math.isnan(v):
            continue
        met = v <= bound if op == "<=" else v >= bound
        lines.append(f"{what}: {v:.3g} (target {op} {bound:g}) {'met' if met else 'NOT met'}")
    return lines
