"""The loop that joins plant, controller and recorder.

Plant, controller and recorder are separate, joined by one short loop.  Every sample period
ts (10 ms by default) the plant places the human limb and samples its sensors, the
controller turns the :class:`~exo_mj.measurement.Measurement` into a valve command, the plant
holds that command (zero-order hold) over ``ts/dt`` physics steps, and the recorder stores the
ground truth at the sampling instant, the measurement and the controller's diagnostics.  Before t = 0 the same loop runs unrecorded for
:data:`SETTLE_S` with the human held still at q_h(0) (the settling pre-roll), so that every run
starts with plant and controller settled at the initial posture, as on a rig where the
controller is on before a trial begins.  A
diverging plant (non-finite state or a pressure above ``hyd_max_pressure_pa``) and Ctrl-C both
end the run early with a partial trajectory and a status, never with lost data.

This loop is the reference.  For the built-in cascade and Set1 tracker on the native plugin,
:func:`simulate` runs the same loop with each sample's work but the physics step compiled
(:mod:`exo_mj.tick`), bit-identical to this one; everything else runs here.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from .control.base import Controller
from .model import KneeExoModel
from .params import MAX_DURATION_S, ParameterError, SensorParams
from .plant import HumanMotion, Plant, PlantTruth, SimulationDiverged, initial_state, substeps_per_sample
from .trajectory import Trajectory, TrajectoryBuffer

__all__ = ["SETTLE_S", "SimResult", "SimulationDiverged", "initial_state", "simulate", "substeps_per_sample"]

#: Settling pre-roll before t = 0 [s]: the closed loop runs with the human still.  The
#: slowest settling of the built-in loops is the adaptation of θ̂e (C3, poles at −k2/2 =
#: −5 1/s) and of θ̂2 (FARC), both within about a second; 2 s leaves them settled, and the
#: test of the settled start checks it on every Set2–Set4 row.
SETTLE_S = 2.0


@dataclass
class SimResult:
    """A finished (or partial) run."""

    trajectory: Trajectory
    status: str  #: "completed", "interrupted" or "failed"
    message: str
    wall_time_s: float
    physics_steps: int  #: physics steps taken, settling pre-roll included
    settle_s: float = 0.0  #: settling pre-roll run before t = 0 [s]


def simulate(
    km: KneeExoModel,
    controller: Controller,
    human: HumanMotion,
    *,
    duration_s: float,
    sensors: SensorParams = SensorParams(),
    seed: int = 0,
    q0_rad: float | None = None,
    record_poses: bool = True,
    progress: Callable[[float], None] | None = None,
    delay_samples: int = 0,
    native_plugin: bool | None = None,
    settle_s: float = SETTLE_S,
    initial_act: tuple[float, float, float] | None = None,
    native_tick: bool | None = None,
) -> SimResult:
    """Run one closed-loop simulation.

    Args:
        km: validated model.
        controller: called every ``sensors.sample_time_s`` with a Measurement.
        human: intent q_h(t); the human limb follows it exactly at the sampling instants
            and at constant velocity in between.
        duration_s: simulated time [s], in (0, MAX_DURATION_S].
        sensors: sampling, quantisation and noise.
        seed: seeds the sensor noise (the only randomness of the loop).
        q0_rad: initial knee angle; default q_h(0).
        record_poses: also record body/site poses for the 3D view.
        progress: called with the fraction done, about 100 times per run.
        delay_samples: computation/transport delay of the valve command in whole samples; the
            command computed at t_k acts from t_(k+delay) (0: at once, as in the paper's
            design; real 100 Hz rigs have up to one sample).  Column ``u`` is what acts.
        native_plugin: the hydraulic plugin (KneeExoModel.plugin): None = native if numba
            loads, True = native, False = the readable Python one; same results.
        settle_s: settling pre-roll before t = 0 [s] (module docstring), in [0, MAX_DURATION_S];
            rounded to whole samples; 0 starts the loop at t = 0 from the static holding
            pressures (open-loop replays and the identification's excitation do).
        initial_act: (P1 [Pa], P2 [Pa], x_v [-]) at t = 0 instead of the holding pressures
            with the spool centred (Plant.reset).
        native_tick: None = run each sample's work but the physics step as one compiled call
            (:mod:`exo_mj.tick`) when the loop is a built-in one it supports, else this
            module's loop; False = always this module's loop; True = require the compiled
            tick (ParameterError if it does not support the loop).  Same results.
    """
    if not (native_tick is None or isinstance(native_tick, bool)):
        raise ParameterError(f"native_tick = {native_tick!r} must be True, False or None")
    plant = Plant(km, sensors, delay_samples=delay_samples, native_plugin=native_plugin)
    ok = isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and 0 < duration_s <= MAX_DURATION_S
    if not ok:
        raise ParameterError(f"duration_s = {duration_s!r} must be a number in (0, {MAX_DURATION_S:g}] s")
    ts = sensors.sample_time_s
    n_ticks = int(round(duration_s / ts))
    if n_ticks < 1:
        raise ParameterError(f"duration_s = {duration_s} s is shorter than one sample ({ts} s)")
    ok = isinstance(settle_s, (int, float)) and math.isfinite(settle_s) and 0 <= settle_s <= MAX_DURATION_S
    if not ok:
        raise ParameterError(f"settle_s = {settle_s!r} must be a number in [0, {MAX_DURATION_S:g}] s")
    n_settle = int(round(settle_s / ts))
    with plant:
        plant.reset(human, n_ticks, seed=seed, q0_rad=q0_rad, settle_samples=n_settle, initial_act=initial_act)
        names = (plant.body_names, plant.site_names) if record_poses else ((), ())
        buf = TrajectoryBuffer.for_run(PlantTruth._fields, controller.diagnostic_names, n_ticks, *names)
        fast = native_tick is not False and _tick().supported(plant, controller)
        if native_tick and not fast:
            raise ParameterError("native_tick = True, but the compiled tick does not support this controller or plant")
        if fast:
            _tick().compiled_tick()  # compiled or loaded from numba's cache once per process, untimed
            t_wall = time.perf_counter()
            status, message, settled, _ = _tick().run(plant, controller, buf, n_ticks, n_settle, record_poses, progress)
        else:
            # Bound once: the loop runs every sample.
            measure, hold, truth, advance = plant.measure, plant.hold, plant.truth, plant.advance
            update, diagnostics, record = controller.update, controller.diagnostics, buf.record
            status, message, k, settled = "completed", "ok", 0, 0
            every = max(1, n_ticks // 100)
            t_wall = time.perf_counter()
            try:
                for settled in range(n_settle):  # unrecorded, the human still at q_h(0)
                    meas = measure()
                    if settled == 0:
                        controller.reset(meas)
                    hold(update(meas))
                    advance()
                settled = n_settle
                for k in range(n_ticks):
                    meas = measure()
                    if k == 0 and n_settle == 0:
                        controller.reset(meas)
                    hold(update(meas))  # acts during [t_k, t_k + ts)
                    if record_poses:
                        plant.poses_into(*buf.poses())
                    record(truth(), meas, diagnostics())
                    advance()
                    if progress is not None and k % every == 0:
                        progress(k / n_ticks)
            except SimulationDiverged as exc:
                status, message = (
                    "failed",
                    str(exc) + ("" if settled == n_settle else " (during the settling pre-roll)"),
                )
            except KeyboardInterrupt:
                t_now = k * ts if settled == n_settle else (settled - n_settle) * ts
                status, message = "interrupted", f"interrupted by the user at t = {t_now:.3f} s"
        wall = time.perf_counter() - t_wall
    if progress is not None:
        progress(1.0)
    return SimResult(
        trajectory=buf.trajectory(),
        status=status,
        message=message,
        wall_time_s=wall,
        physics_steps=(settled + buf.n) * plant.substeps,
        settle_s=n_settle * ts,
    )


def _tick():
    """:mod:`exo_mj.tick`, imported on first use (it imports the controllers)."""
    from . import tick

    return tick
