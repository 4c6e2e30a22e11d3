"""One simulating command end to end: model → controller → loop → files.

Every simulating command writes ``DIR/result.json`` (schema ``exo_mj.result/1``),
``DIR/timeseries.csv`` and, unless disabled, a Rerun recording.  A run that fails or is
interrupted still writes all three from the rows it has, with ``"status"`` saying so.
"""

from __future__ import annotations

import csv
import io
import math
import platform
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from . import __version__
from .experiments import MAX_DURATION_S, ExperimentConfig, build_experiment
from .human import Hold
from .metrics import run_metrics
from .model import BODY_NAMES, KneeExoModel, load_model
from .params import ParameterError, SensorParams
from .sim import SimResult, simulate

SCHEMA = "exo_mj.result/1"


class OutputError(OSError):
    """The output location cannot be written."""


@dataclass(frozen=True)
class RerunSink:
    """Where the Rerun recording goes: a file (default ``DIR/run.rrd``), a viewer, or nowhere."""

    rrd_path: Path | None = None
    spawn: bool = False
    connect_url: str | None = None
    enabled: bool = True

    def describe(self, out_dir: Path) -> dict[str, Any]:
        if not self.enabled:
            return {"mode": "none"}
        if self.spawn:
            return {"mode": "spawn"}
        if self.connect_url:
            return {"mode": "connect", "url": self.connect_url}
        return {"mode": "file", "path": str(self.file_path(out_dir))}

    def file_path(self, out_dir: Path) -> Path:
        return self.rrd_path if self.rrd_path is not None else out_dir / "run.rrd"

    def check(self, out_dir: Path) -> None:
        """Fail before simulating if the recording file cannot be written."""
        if self.enabled and not (self.spawn or self.connect_url):
            prepare_out_dir(self.file_path(out_dir).resolve().parent)


def plausibility_warnings(metrics: dict[str, float]) -> list[str]:
    """Signs that a run that completed is not a meaningful experiment."""
    out = []
    if metrics.get("valve_saturated_fraction", 0.0) > 0.2:
        out.append(f"the valve saturated {100 * metrics['valve_saturated_fraction']:.0f} % of the time")
    if metrics.get("cavitation_fraction", 0.0) > 0.05:
        out.append(f"a chamber sat at the cavitation floor {100 * metrics['cavitation_fraction']:.0f} % of the time")
    if metrics.get("end_stop_fraction", 0.0) > 0.05:
        out.append(f"the knee was at an end stop {100 * metrics['end_stop_fraction']:.0f} % of the time")
    return out


def prepare_out_dir(out_dir: str | Path) -> Path:
    """Create ``out_dir`` and prove it is writable, or fail with a clear OutputError."""
    p = Path(out_dir)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".exo_mj_write_test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"cannot write to output directory {p}: {exc.strerror or exc}") from None
    return p


def write_outputs(
    *,
    command: str,
    config: dict[str, Any],
    km: KneeExoModel,
    controller_config: dict[str, Any],
    res: SimResult,
    out_dir: Path,
    sink: RerunSink,
    recording_name: str,
) -> dict[str, Any]:
    """Write timeseries.csv, the Rerun recording and result.json; return the result payload."""
    from .record import log_trajectory, scene_from_model, write_result_json, write_timeseries_csv

    traj = res.trajectory
    status, message = res.status, res.message
    csv_path = out_dir / "timeseries.csv"
    write_timeseries_csv(traj, csv_path)
    rrd_info = sink.describe(out_dir)
    if sink.enabled:
        try:
            log_trajectory(
                traj,
                rrd_path=None if (sink.spawn or sink.connect_url) else sink.file_path(out_dir),
                spawn=sink.spawn,
                connect_url=sink.connect_url,
                recording_name=recording_name,
                scene=scene_from_model(km.model, BODY_NAMES),
            )
        except Exception as exc:  # the CSV and JSON must still be written
            rrd_info["error"] = f"{type(exc).__name__}: {exc}"
            if status == "completed":
                status, message = "failed", f"writing the Rerun recording failed: {exc}"
    metrics = run_metrics(traj, km.hyd.valve_limit, km.hyd.cavitation_pa, km.q_range_rad)
    payload = {
        "schema": SCHEMA,
        "command": command,
        "status": status,
        "message": message,
        "model": {"path": str(km.path), "sha256": km.sha256, "edits": km.edits},
        "config": config,
        "controller": controller_config,
        "metrics": metrics,
        "warnings": plausibility_warnings(metrics),
        "plant": km.plant_dict(),
        "outputs": {"timeseries": str(csv_path), "rerun": rrd_info},
        "run": {
            "samples": traj.n,
            "physics_steps": res.physics_steps,
            "wall_time_s": res.wall_time_s,
            "exo_mj": __version__,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
    }
    write_result_json(out_dir / "result.json", payload)
    return payload


def run_experiment(
    cfg: ExperimentConfig,
    *,
    out_dir: str | Path,
    model_path: str | Path | None = None,
    sink: RerunSink = RerunSink(),
    sensors: SensorParams = SensorParams(),
    command: str = "run",
    progress: Callable[[float], None] | None = None,
    gains: dict[str, float] | None = None,
    delay_samples: int = 0,
    nominal: tuple[dict[str, float], dict[str, str]] | None = None,
) -> dict[str, Any]:
    """Simulate one experiment configuration and write its outputs to ``out_dir``.

    ``gains``: controller overrides by field name (exo_mj.control.make_controller);
    ``delay_samples``: valve-command delay in samples (exo_mj.sim.simulate);
    ``nominal``: an identified θ̂(0) as (NominalModel overrides, provenance), as
    :func:`exo_mj.identify.load_nominal` returns it; ``gains`` still override it.  result.json
    records it under ``controller.nominal_source`` ("paper" without one).
    """
    out = prepare_out_dir(out_dir)
    sink.check(out)
    beliefs, source = nominal if nominal is not None else ({}, "paper")
    km, controller, human = build_experiment(
        cfg, model_path=model_path, sensors=sensors, gains={**beliefs, **(gains or {})}
    )
    res = simulate(
        km,
        controller,
        human,
        duration_s=cfg.duration_s,
        sensors=sensors,
        seed=cfg.seed,
        progress=progress,
        delay_samples=delay_samples,
    )
    name = f"{cfg.experiment} {(cfg.high + '+') if cfg.high else ''}{cfg.low}"
    return write_outputs(
        command=command,
        config={
            **cfg.to_dict(),
            "sensors": sensors.__dict__.copy(),
            "delay_samples": delay_samples,
            "gains": dict(gains or {}),
        },
        km=km,
        controller_config={**controller.config_dict(), "nominal_source": source},
        res=res,
        out_dir=out,
        sink=sink,
        recording_name=name,
    )


class ValveReplay:
    """Open-loop 'controller': the valve command of a ``t_s,u`` table, held between samples."""

    diagnostic_names: tuple[str, ...] = ()

    def __init__(self, t_s: np.ndarray, u: np.ndarray, source: str = "") -> None:
        self.t_s = np.asarray(t_s, dtype=float)
        self.u = np.asarray(u, dtype=float)
        self.source = source

    @classmethod
    def from_csv(cls, path: str | Path) -> ValveReplay:
        """Read a CSV with header ``t_s,u``; times strictly increasing, values finite."""
        p = Path(path)
        if not p.is_file():
            raise ParameterError(f"valve file not found: {p}")
        try:
            text = p.read_bytes().decode("utf-8-sig")  # -sig: spreadsheet programs write a BOM
        except UnicodeDecodeError as exc:
            raise ParameterError(f"valve file {p} is not UTF-8 text: {exc.reason} at byte {exc.start}") from None
        reader = csv.reader(io.StringIO(text, newline=""))
        header = [h.strip() for h in next(reader, [])]
        if "t_s" not in header or "u" not in header:
            raise ParameterError(f"valve file {p} needs a header with columns t_s,u (got {header})")
        it, iu = header.index("t_s"), header.index("u")
        t, u = [], []
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                t.append(float(row[it]))
                u.append(float(row[iu]))
            except (ValueError, IndexError):
                raise ParameterError(f"valve file {p} line {lineno}: cannot read t_s,u from {row}") from None
        t_arr, u_arr = np.array(t), np.array(u)
        if t_arr.size == 0:
            raise ParameterError(f"valve file {p} has no samples")
        if not (np.all(np.isfinite(t_arr)) and np.all(np.isfinite(u_arr))):
            raise ParameterError(f"valve file {p} contains non-finite values")
        if np.any(np.diff(t_arr) <= 0):
            raise ParameterError(f"valve file {p}: t_s must be strictly increasing")
        return cls(t_arr, u_arr, str(p))

    def reset(self, meas) -> None:
        pass

    def update(self, meas) -> float:
        i = int(np.searchsorted(self.t_s, meas.t_s + 1e-12, side="right")) - 1
        return float(self.u[i]) if i >= 0 else 0.0

    def diagnostics(self) -> dict[str, float]:
        return {}

    def config_dict(self) -> dict[str, Any]:
        return {"kind": "valve_replay", "source": self.source, "samples": int(self.t_s.size)}


def run_replay(
    valve_csv: str | Path,
    *,
    out_dir: str | Path,
    model_path: str | Path | None = None,
    duration_s: float | None = None,
    sink: RerunSink = RerunSink(),
    sensors: SensorParams = SensorParams(),
    seed: int = 0,
    detach_human: bool = False,
) -> dict[str, Any]:
    """Open-loop run driven by a valve CSV.

    Knee and human start at the angles of keyframe ``home`` (edit it to start elsewhere) and
    the human holds that posture (``detach_human``: no human spring at all).  The valve starts
    where the replay does: the spool at u(0) (saturated to ±valve_limit) and the chamber
    pressures at that spool's pressure equilibrium Ṗ1 = Ṗ2 = 0 at rest at the home angle
    (:func:`exo_mj.rig.pressure_equilibrium`), so a replay that holds u(0) starts settled
    instead of with the transient from the leak-free null.
    """
    out = prepare_out_dir(out_dir)
    sink.check(out)
    replay = ValveReplay.from_csv(valve_csv)
    duration = float(replay.t_s[-1]) + sensors.sample_time_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
        raise ParameterError(f"duration {duration_s!r} s is invalid; it must be > 0 s and <= {MAX_DURATION_S:g} s")
    km = load_model(model_path, interface_stiffness_nm_rad=0.0 if detach_human else None)
    key_qpos = km.model.key_qpos[km.key_home]
    q0, qh0 = float(key_qpos[km.knee_qpos]), float(key_qpos[km.human_qpos])
    from .rig import pressure_equilibrium

    xv0 = float(np.clip(replay.u[0], -km.hyd.valve_limit, km.hyd.valve_limit))
    p1, p2 = pressure_equilibrium(km.hyd, q0, xv0)
    res = simulate(
        km, replay, Hold(qh0), duration_s=duration, sensors=sensors, seed=seed, q0_rad=q0, initial_act=(p1, p2, xv0)
    )
    return write_outputs(
        command="replay",
        config={
            "valve": str(valve_csv),
            "duration_s": duration,
            "seed": seed,
            "q0_rad": q0,
            "qh0_rad": qh0,
            "detach_human": detach_human,
            "initial_pressures_pa": [p1, p2],
            "initial_spool": xv0,
            "sensors": sensors.__dict__.copy(),
        },
        km=km,
        controller_config=replay.config_dict(),
        res=res,
        out_dir=out,
        sink=sink,
        recording_name=f"replay {Path(valve_csv).name}",
    )


def stderr_progress(label: str) -> Callable[[float], None]:
    """A one-line progress bar on stderr (only when stderr is a terminal)."""
    if not sys.stderr.isatty():
        return lambda _f: None

    def show(frac: float) -> None:
        n = int(frac * 30)
        sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * frac:5.1f}%")
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show
