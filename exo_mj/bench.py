"""Speed of the plant, measured in one process on one model so ratios are meaningful.

* raw: ``mj_step(nstep=N)`` on the same model with no hydraulic callbacks installed
  (MuJoCo then applies zero user forces): the floor any plugin is compared with;
* plant: the same call with the hydraulic plugin installed, valve held open;
* closed loop: the full loop of exo_mj.sim (FARC+C3 at 100 Hz, sensors, recording).

Each number is the median over ``repeats`` runs of ``seconds`` of simulated time.
"""

from __future__ import annotations

import statistics
import time

import mujoco

from .experiments import configure, human_motion
from .model import load_model
from .sim import initial_state, simulate


def _median_us_per_step(fn, steps: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) / steps * 1e6


def run_bench(model_path=None, seconds: float = 5.0, repeats: int = 3) -> dict[str, float | int | str]:
    from .control import make_controller

    km = load_model(model_path)
    m = km.model
    d = mujoco.MjData(m)
    steps = int(round(seconds / km.dt_s))

    def raw():
        initial_state(km, d, 0.3, 0.3)
        mujoco.mj_step(m, d, nstep=steps)

    def plant():
        initial_state(km, d, 0.3, 0.3)
        d.ctrl[km.plugin_ids.cylinder] = 0.05
        with km.plugin(d):
            mujoco.mj_step(m, d, nstep=steps)

    cfg = configure("set3", duration_s=seconds)
    human = human_motion(cfg.seed, seconds)

    def closed(record_poses: bool):
        ctrl = make_controller("farc", "c3", km.hyd)
        return lambda: simulate(km, ctrl, human, duration_s=seconds, record_poses=record_poses)

    raw_us = _median_us_per_step(raw, steps, repeats)
    plant_us = _median_us_per_step(plant, steps, repeats)
    closed_us = _median_us_per_step(closed(True), steps, repeats)
    closed_nopose_us = _median_us_per_step(closed(False), steps, repeats)
    return {
        "physics_steps_per_run": steps,
        "timestep_s": km.dt_s,
        "raw_us_per_step": raw_us,
        "plant_us_per_step": plant_us,
        "closed_loop_us_per_step": closed_us,
        "plant_vs_raw": plant_us / raw_us,
        "closed_loop_vs_raw": closed_us / raw_us,
        "closed_loop_vs_plant": closed_us / plant_us,
        "pose_recording_overhead": closed_us / closed_nopose_us - 1.0,
        "realtime_factor_closed_loop": 1e6 / (closed_us * steps / seconds) if closed_us > 0 else float("nan"),
    }
