"""MuJoCo's interactive viewer on a running experiment (``exo-mj view``).

The viewer is ``mujoco.viewer.launch_passive``: it draws the plant's ``MjData`` in its own
thread while this module runs the closed loop of :func:`exo_mj.sim.simulate` (plant with its
hydraulic plugin, sensors, the experiment's controller) one sample at a time, paced to real
time, under the viewer's lock.  Nothing is recorded; ``exo-mj run`` is the way to get data.

It needs a display (GLFW opens a window).  Without one, :func:`require_display` raises
:class:`NoDisplay` at once, before any window code runs (``launch_passive`` waits forever for
a window that a headless GLFW never opens).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

from .experiments import ExperimentConfig, build_experiment
from .params import SensorParams
from .plant import Plant, SimulationDiverged

NO_DISPLAY_HINT = (
    "exo-mj view needs a display (set DISPLAY or WAYLAND_DISPLAY); without one, use "
    "`exo-mj run ... --video FILE.mp4` or `exo-mj render RUN_DIR`, or open the run's run.rrd in the Rerun viewer"
)


class ViewResult(NamedTuple):
    """How a viewed run ended."""

    status: str  #: "completed", "closed" (window closed) or "failed"
    message: str  #: "ok", or why it stopped
    simulated_s: float  #: simulated time shown [s]
    wall_s: float  #: wall time of the loop, from the first sample [s] (≥ simulated_s: real-time pace)


class NoDisplay(RuntimeError):
    """No display to open the viewer's window on."""


def require_display() -> None:
    """Raise :class:`NoDisplay` unless a window can be opened (GLFW initialises)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NoDisplay(NO_DISPLAY_HINT)
    try:
        import glfw

        if not glfw.init():
            raise NoDisplay(NO_DISPLAY_HINT)
    except ImportError:
        raise NoDisplay(f"{NO_DISPLAY_HINT} (and the glfw package is missing)") from None


def view_experiment(
    cfg: ExperimentConfig,
    *,
    model_path: str | Path | None = None,
    sensors: SensorParams = SensorParams(),
    gains: dict[str, float] | None = None,
) -> ViewResult:
    """Run ``cfg`` in the viewer at real-time pace until it ends or the window is closed.

    Returns how it ended (:class:`ViewResult`).
    """
    require_display()
    import mujoco.viewer

    km, controller, human = build_experiment(cfg, model_path=model_path, sensors=sensors, gains=gains)
    ts = sensors.sample_time_s
    n = int(round(cfg.duration_s / ts))
    with Plant(km, sensors) as plant:
        plant.reset(human, n, seed=cfg.seed)
        with mujoco.viewer.launch_passive(km.model, plant.data) as viewer:
            t0 = time.perf_counter()
            k = 0
            while k < n:
                if not viewer.is_running():
                    return ViewResult("closed", "the viewer window was closed", k * ts, time.perf_counter() - t0)
                with viewer.lock():
                    meas = plant.measure()
                    if k == 0:
                        controller.reset(meas)
                    plant.hold(controller.update(meas))
                    try:
                        plant.advance()
                    except SimulationDiverged as exc:
                        return ViewResult("failed", str(exc), (k + 1) * ts, time.perf_counter() - t0)
                k += 1
                viewer.sync()
                lag = t0 + k * ts - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
            return ViewResult("completed", "ok", n * ts, time.perf_counter() - t0)
