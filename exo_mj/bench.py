"""Speed of the plant, measured in one process on one model so ratios are meaningful.

* raw: ``mj_step(nstep=N)`` on the same model with no hydraulic callbacks installed
  (MuJoCo then applies zero user forces): the floor any plugin is compared with;
* plant: the same call with the Python hydraulic plugin installed, valve held open;
* fast plant: the same with the native plugin (exo_mj.fastpath, numba), if numba is installed;
* closed loop: the full loop of exo_mj.sim (FARC+C3 at 100 Hz, sensors, recording) with the
  native plugin if available (``closed_loop_py_us_per_step``: with the Python plugin);
* recording overhead: the closed loop recording poses for the 3D view against not recording
  them (the per-tick trajectory is the loop's output and is always recorded);
* start-up: a fresh interpreter importing what a run needs, plus loading the native
  callbacks from numba's on-disk cache (``startup_s``; ``startup_python_s`` without the
  native path) or, with an empty cache, compiling them (``startup_cold_s``, a first run);
* sweep throughput: ``exo_mj.sweep.sweep_throughput`` with 1 and 2 worker processes, if
  that function exists.

The machines are shared, so every variant runs once per repeat, interleaved, and each number
is the median over ``repeats`` runs of ``seconds`` of simulated time.
"""

from __future__ import annotations

import contextlib
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Callable

import mujoco

from .experiments import configure, human_motion
from .hydraulics import make_plugin, numba_available
from .model import KneeExoModel, load_model
from .sim import initial_state, simulate

_STARTUP_PYTHON = "import exo_mj.sim, exo_mj.control"
_STARTUP_FAST = _STARTUP_PYTHON + "; import exo_mj.fastpath as f; f.warm_up()"


def _interleaved_medians(variants: dict[str, Callable[[], None]], repeats: int) -> dict[str, float]:
    """Median wall time [s] of each variant; each repeat runs every variant once, in turn."""
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


@contextlib.contextmanager
def _plugin_kind(fast: bool):
    """Make ``KneeExoModel.plugin`` (what exo_mj.sim installs) return the chosen plugin."""
    original = KneeExoModel.plugin

    def plugin(self, data, *args, **kwargs):
        return make_plugin(self.model, data, self.hyd, self.plugin_ids, fast=fast)

    KneeExoModel.plugin = plugin
    try:
        yield
    finally:
        KneeExoModel.plugin = original


def startup_seconds(statement: str, repeats: int = 3, env: dict[str, str] | None = None) -> float:
    """Median wall time [s] of ``statement`` in a fresh interpreter (imports included)."""
    code = f"import time; t = time.perf_counter(); {statement}; print(time.perf_counter() - t)"
    out = []
    for _ in range(repeats):
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
        out.append(float(res.stdout.strip().splitlines()[-1]))
    return statistics.median(out)


def cold_startup_seconds() -> float:
    """Start-up of the native path with an empty numba cache: a first run, compiling everything."""
    with tempfile.TemporaryDirectory(prefix="exo_mj_numba_cache_") as cache:
        return startup_seconds(_STARTUP_FAST, 1, env={**os.environ, "NUMBA_CACHE_DIR": cache})


def _sweep(n_runs: int, duration_s: float) -> tuple[float, float, float, str]:
    """Steady-state sweep throughput [runs/s] with 1 and 2 workers and the 2-worker pool
    start-up [s], or NaN and the reason."""
    try:
        from .sweep import sweep_throughput
    except (ImportError, AttributeError) as exc:
        return math.nan, math.nan, math.nan, f"exo_mj.sweep.sweep_throughput unavailable ({exc})"
    one, _ = sweep_throughput(n_runs, duration_s, 1)
    two, startup = sweep_throughput(n_runs, duration_s, 2)
    return one, two, startup, "ok"


def run_bench(
    model_path=None,
    seconds: float = 5.0,
    repeats: int = 3,
    *,
    startup: bool = True,
    sweep_runs: int = 8,
    sweep_duration_s: float | None = None,
) -> dict[str, float | int | str]:
    """Measure the plant and the loop (see the module docstring).

    ``startup=False`` skips the fresh-interpreter start-up timing, ``sweep_runs=0`` the sweep;
    each sweep run simulates ``sweep_duration_s`` (default ``seconds``).
    """
    from .control import make_controller

    km = load_model(model_path)
    m = km.model
    d = mujoco.MjData(m)
    steps = int(round(seconds / km.dt_s))
    fast = numba_available()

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

    def closed(fast_plugin: bool, record_poses: bool):
        def run():
            ctrl = make_controller("farc", "c3", km.hyd)
            with _plugin_kind(fast_plugin):
                simulate(km, ctrl, human, duration_s=seconds, record_poses=record_poses)

        return run

    variants = {"raw": raw, "plant": plant(False), "closed_python": closed(False, True)}
    if fast:
        variants |= {"fast_plant": plant(True), "closed": closed(True, True), "closed_nopose": closed(True, False)}
    else:
        variants |= {"closed": variants["closed_python"], "closed_nopose": closed(False, False)}
    # One untimed pass: compile or load the native callbacks, warm caches.
    for fn in variants.values():
        fn()
    us = {k: v / steps * 1e6 for k, v in _interleaved_medians(variants, repeats).items()}
    raw_us, plant_us, closed_us = us["raw"], us["plant"], us["closed"]
    fast_us = us.get("fast_plant", math.nan)
    recording = closed_us / us["closed_nopose"] - 1.0

    out: dict[str, float | int | str] = {
        "physics_steps_per_run": steps,
        "timestep_s": km.dt_s,
        "plugin": "native (numba cfunc)" if fast else "python (numba not installed)",
        "raw_us_per_step": raw_us,
        "plant_us_per_step": plant_us,
        "fast_plant_us_per_step": fast_us,
        "closed_loop_us_per_step": closed_us,
        "closed_loop_py_us_per_step": us["closed_python"],
        "plant_vs_raw": plant_us / raw_us,
        "fast_plant_vs_raw": fast_us / raw_us,
        "closed_loop_vs_raw": closed_us / raw_us,
        "closed_loop_vs_plant": closed_us / (fast_us if fast else plant_us),
        "recording_overhead": recording,
        "pose_recording_overhead": recording,
        "realtime_factor_closed_loop": 1e6 / (closed_us * steps / seconds) if closed_us > 0 else math.nan,
    }
    if startup:
        out["startup_python_s"] = startup_seconds(_STARTUP_PYTHON, repeats)
        out["startup_s"] = startup_seconds(_STARTUP_FAST, repeats) if fast else out["startup_python_s"]
        out["startup_fast_extra_s"] = out["startup_s"] - out["startup_python_s"]
        out["startup_cold_s"] = cold_startup_seconds() if fast else out["startup_python_s"]
    if sweep_runs > 0:
        one, two, pool_s, note = _sweep(sweep_runs, seconds if sweep_duration_s is None else sweep_duration_s)
        out["sweep_runs_per_s_1_worker"] = one
        out["sweep_runs_per_s_2_workers"] = two
        out["sweep_pool_startup_s"] = pool_s
        out["sweep_speedup_2_workers"] = two / one if one > 0 else math.nan
        out["sweep_note"] = note
    return out
