"""One simulating command end to end: model → controller → loop → files.

Every simulating command writes ``DIR/result.json`` (schema ``exo_mj.result/1``),
``DIR/timeseries.csv`` and, unless disabled, a Rerun recording.  A run that fails or is
interrupted still writes all three from the rows it has, with ``"status"`` saying so.

The output directory is a transaction (:class:`RunOutputs`): every input is checked before
DIR is created or touched; then the run locks DIR (a second command on it is refused), replaces
the older run's result.json by one with status ``"running"`` and removes the older run's
timeseries.csv and recording, so no file of an older run can be mistaken for this one's.  Each
output is written to a temporary sibling (``.NAME.XXXX.tmp``) and renamed into place only
when complete, result.json last.  A run killed outright (SIGKILL, power loss) leaves
``"running"``; any other end leaves ``"completed"``, ``"failed"`` or ``"interrupted"``.
"""

from __future__ import annotations

import csv
import io
import math
import os
import platform
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from . import __version__, signals
from .experiments import MAX_DURATION_S, ExperimentConfig, build_experiment
from .files import LOCK_NAME, DirLock, DirLockedError, move_into_place, temp_sibling
from .human import Hold
from .metrics import run_metrics
from .model import BODY_NAMES, KneeExoModel, load_model
from .params import TESTED_TIMESTEP_MAX_S, ParameterError, SensorParams
from .sim import SimResult, simulate, substeps_per_sample

SCHEMA = "exo_mj.result/1"
#: A run's own files in DIR besides the recording (which is DIR/run.rrd unless --rrd says otherwise).
OUTPUT_NAMES = ("result.json", "timeseries.csv")
#: How long a live viewer (--spawn, --connect) may take to accept the recording [s]: a dead or
#: stuck viewer costs at most this (twice: connect check and flush) and a warning.
VIEWER_TIMEOUT_S = 5.0


class OutputError(OSError):
    """The output location cannot be written (before a run starts: bad input, exit 2)."""


class OutputWriteError(OutputError):
    """An output could not be written while the run was being saved (full disk, I/O error)."""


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

    @property
    def to_file(self) -> bool:
        return self.enabled and not (self.spawn or self.connect_url)

    def check(self, out_dir: Path) -> None:
        """Fail before simulating if the recording file cannot be written: a directory, one of
        the run's own outputs (result.json, timeseries.csv, the lock) or an unwritable place.
        Creates nothing: ``out_dir`` need not exist yet."""
        if not self.to_file:
            return
        p = self.file_path(out_dir)
        if p.is_dir():
            raise OutputError(f"--rrd {p} is a directory; give a file path, e.g. {p / 'run.rrd'}")
        own = {Path(out_dir).resolve()} | {(Path(out_dir) / n).resolve() for n in (*OUTPUT_NAMES, LOCK_NAME)}
        if p.resolve() in own:
            raise OutputError(f"--rrd {p} is one of the run's own output files; choose another path")
        parent = p.resolve().parent
        while not parent.exists():  # the nearest existing ancestor must be a writable directory
            parent = parent.parent
        if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
            raise OutputError(f"cannot write the recording {p}: {parent} is not a writable directory")


def contacts_switched_off_for_colliding_geoms(model) -> bool:
    """Whether contacts are disabled although two geoms could collide (their contype and
    conaffinity bits overlap): a user who added a contact geom and kept the default model's
    ``<flag contact="disable"/>``."""
    if not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return False
    t, a = model.geom_contype, model.geom_conaffinity
    return bool(((t[:, None] & a[None, :]) | (a[:, None] & t[None, :])).astype(bool)[~np.eye(len(t), dtype=bool)].any())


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


def check_out_dir(out_dir: str | Path) -> Path:
    """Fail with a clear OutputError if ``out_dir`` cannot be created and written; create nothing
    (so that input rejected later leaves no empty directory behind)."""
    p = Path(out_dir)
    if p.exists() and not p.is_dir():
        raise OutputError(f"cannot write to output directory {p}: it is a file")
    parent = p.resolve()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        why = "is not a directory" if not parent.is_dir() else "is not writable"
        raise OutputError(f"cannot write to output directory {p}: {parent} {why}")
    return p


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


class RunOutputs:
    """The output directory of one run as a transaction (see the module docstring).

    ``with RunOutputs(out_dir, sink, command, config) as outs:`` locks DIR (a second command on
    it raises OutputError: exit 2), replaces the older run's result.json by a ``"running"`` one
    and removes its timeseries.csv and recording.  :func:`write_outputs` then writes the new
    files and calls :meth:`finished`.  If the block ends before that (Ctrl-C or SIGTERM before
    the loop caught it, an exception), result.json is rewritten with status ``"interrupted"``
    or ``"failed"`` and the reason, and the lock is released.
    """

    def __init__(self, out_dir: str | Path, sink: RerunSink, command: str, config: dict[str, Any]) -> None:
        self.out = Path(out_dir)
        self.sink = sink
        self.command = command
        self.config = config
        self._lock: DirLock | None = None
        self._done = False

    def _stub(self, status: str, message: str) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "command": self.command,
            "status": status,
            "message": message,
            "config": self.config,
            "run": {"pid": os.getpid(), "started_utc": self._started, "exo_mj": __version__},
        }

    def __enter__(self) -> RunOutputs:
        from .record import write_result_json

        out = prepare_out_dir(self.out)
        self._lock = DirLock(out)
        try:
            self._lock.__enter__()
        except DirLockedError as exc:
            self._lock = None
            raise OutputError(str(exc)) from None
        except OSError as exc:
            self._lock = None
            raise OutputError(f"cannot lock output directory {out}: {exc.strerror or exc}") from None
        self._started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        try:
            with signals.deferred():
                write_result_json(
                    out / "result.json",
                    self._stub(
                        "running",
                        f"started {self._started} by process {os.getpid()}; if no such process runs, "
                        "it was killed before it could write its outputs",
                    ),
                )
                stale = [out / "timeseries.csv"] + ([self.sink.file_path(out)] if self.sink.to_file else [])
                for f in stale:
                    f.unlink(missing_ok=True)
        except OSError as exc:
            self.__exit__(None, None, None)
            raise OutputError(f"cannot write to output directory {out}: {exc.strerror or exc}") from None
        return self

    def finished(self) -> None:
        """The final result.json is written."""
        self._done = True

    def __exit__(self, exc_type, exc, tb) -> None:
        from .record import write_result_json

        try:
            if not self._done and exc_type is not None:
                if issubclass(exc_type, KeyboardInterrupt) or signals.caused_by_interrupt(exc):
                    status, message = "interrupted", "stopped before the run's outputs were written"
                else:
                    status, message = "failed", " ".join(f"{exc_type.__name__}: {exc}".split())
                try:
                    with signals.deferred():
                        write_result_json(self.out / "result.json", self._stub(status, message))
                except OSError:
                    pass  # result.json still says "running": not completed either
        finally:
            if self._lock is not None:
                self._lock.__exit__(None, None, None)
                self._lock = None


def _viewer_reachable(url: str, timeout_s: float) -> str | None:
    """None if a TCP connection to the viewer's host:port opens within ``timeout_s``, else why not."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(url.split("+", 1)[1] if url.startswith("rerun+") else url)
    try:
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        return f"bad viewer address {url!r}: {exc}"
    if not host or not port:
        return f"viewer address {url!r} has no host:port"
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return f"no viewer at {host}:{port} ({exc.strerror or exc})"


def _no_display() -> str | None:
    """Why a spawned viewer cannot open a window here (Linux without DISPLAY/WAYLAND_DISPLAY), or None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset), so no viewer can start; use --rrd FILE instead"
    return None


def _write_file(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` into a temporary sibling of ``path``, then rename it into place; the
    temporary file is removed if anything fails."""
    tmp = temp_sibling(path)
    try:
        write(tmp)
        move_into_place(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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
    outputs: RunOutputs | None = None,
) -> dict[str, Any]:
    """Write timeseries.csv, the Rerun recording and result.json; return the result payload.

    Stop requests (SIGINT, SIGTERM) wait until result.json is written (signals.deferred).
    Each file goes to a temporary sibling and is renamed into place when complete.  An OS
    error on the CSV or the recording file (a full disk) skips the remaining files and makes
    the status ``"failed"`` with ``outputs.write_error`` saying why; an OS error on result.json
    itself raises OutputWriteError.  A live viewer that is dead or stuck costs at most
    VIEWER_TIMEOUT_S per step and becomes a warning: the run's files are still written.
    """
    from .record import log_trajectory, scene_from_model, write_result_json, write_timeseries_csv

    traj = res.trajectory
    status, message = res.status, res.message
    csv_path = out_dir / "timeseries.csv"
    rrd_info = sink.describe(out_dir)
    metrics = run_metrics(traj, km.hyd.valve_limit, km.hyd.cavitation_pa, km.q_range_rad)
    warnings = plausibility_warnings(metrics)
    if contacts_switched_off_for_colliding_geoms(km.model):
        warnings.append(
            "the model has geoms that can collide (contype/conaffinity set) but contacts are disabled "
            '(<flag contact="disable"/>): they pass through each other'
        )
    if km.dt_s > TESTED_TIMESTEP_MAX_S:
        warnings.append(
            f"the model's timestep {km.dt_s:g} s is coarser than the {TESTED_TIMESTEP_MAX_S:g} s that the "
            "plant's accuracy tests cover; results may be inaccurate"
        )
    write_error = None
    with signals.deferred() as arrived:
        try:
            _write_file(csv_path, lambda tmp: write_timeseries_csv(traj, tmp))
        except OSError as exc:
            write_error = f"cannot write {csv_path}: {exc.strerror or exc}"
        if sink.enabled and write_error is None:
            recording_id = str(uuid.uuid4())  # in result.json: the run's video recording reuses it
            rrd_info["recording_id"] = recording_id
            kw = dict(
                recording_name=recording_name,
                scene=scene_from_model(km.model, BODY_NAMES),
                recording_id=recording_id,
            )
            try:
                if sink.to_file:
                    _write_file(sink.file_path(out_dir), lambda tmp: log_trajectory(traj, rrd_path=tmp, **kw))
                else:
                    why = _no_display() if sink.spawn else _viewer_reachable(sink.connect_url, VIEWER_TIMEOUT_S)
                    if why is not None:
                        raise ConnectionError(why)
                    log_trajectory(
                        traj, spawn=sink.spawn, connect_url=sink.connect_url, flush_timeout_s=VIEWER_TIMEOUT_S, **kw
                    )
            except OSError as exc:
                if sink.to_file:
                    write_error = f"cannot write the recording {sink.file_path(out_dir)}: {exc.strerror or exc}"
                else:
                    rrd_info["error"] = f"{type(exc).__name__}: {exc}"
                    warnings.append(f"the recording was not sent to the viewer: {exc}")
            except Exception as exc:  # the CSV and JSON must still be written
                rrd_info["error"] = f"{type(exc).__name__}: {exc}"
                if not sink.to_file:
                    warnings.append(f"the recording was not sent to the viewer: {' '.join(str(exc).split())}")
                elif status == "completed":
                    status, message = "failed", f"writing the Rerun recording failed: {exc}"
        if write_error is not None:
            status, message = "failed", write_error
        payload = {
            "schema": SCHEMA,
            "command": command,
            "status": status,
            "message": message,
            "model": {"path": str(km.path), "sha256": km.sha256, "edits": km.edits},
            "config": config,
            "controller": controller_config,
            "metrics": metrics,
            "warnings": warnings,
            "plant": km.plant_dict(),
            "outputs": {"timeseries": str(csv_path), "rerun": rrd_info},
            "run": {
                "samples": traj.n,
                "physics_steps": res.physics_steps,
                "settle_s": res.settle_s,
                "wall_time_s": res.wall_time_s,
                "exo_mj": __version__,
                "mujoco": mujoco.__version__,
                "numpy": np.__version__,
                "python": platform.python_version(),
            },
        }
        if write_error is not None:
            payload["outputs"]["write_error"] = write_error
        try:
            write_result_json(out_dir / "result.json", payload)
        except OSError as exc:
            raise OutputWriteError(f"cannot write {out_dir / 'result.json'}: {exc.strerror or exc}") from None
        if outputs is not None:
            outputs.finished()
    if arrived:
        payload["outputs"]["stop_deferred"] = True  # a stop request came while the files were written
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
    out = check_out_dir(out_dir)
    sink.check(out)
    beliefs, source = nominal if nominal is not None else ({}, "paper")
    km, controller, human = build_experiment(
        cfg, model_path=model_path, sensors=sensors, gains={**beliefs, **(gains or {})}
    )
    _check_duration(cfg.duration_s, sensors, km)
    config = {
        **cfg.to_dict(),
        "sensors": sensors.__dict__.copy(),
        "delay_samples": delay_samples,
        "gains": dict(gains or {}),
    }
    with RunOutputs(out, sink, command, config) as outs:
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
            config=config,
            km=km,
            controller_config={**controller.config_dict(), "nominal_source": source},
            res=res,
            out_dir=out,
            sink=sink,
            recording_name=name,
            outputs=outs,
        )


def _check_duration(duration_s: float, sensors: SensorParams, km: KneeExoModel | None = None) -> None:
    """The loop's own checks of the duration and (with ``km``) the sample time
    (exo_mj.sim.simulate), made before DIR is touched."""
    if km is not None:
        substeps_per_sample(km, sensors.sample_time_s)
    ok = math.isfinite(duration_s) and 0 < duration_s <= MAX_DURATION_S
    if not (ok and round(duration_s / sensors.sample_time_s) >= 1):
        raise ParameterError(
            f"duration {duration_s!r} s is invalid; it must be at least one sample "
            f"({sensors.sample_time_s:g} s) and <= {MAX_DURATION_S:g} s"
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
    out = check_out_dir(out_dir)
    sink.check(out)
    replay = ValveReplay.from_csv(valve_csv)
    if duration_s is None:
        duration = float(replay.t_s[-1]) + sensors.sample_time_s
        if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
            raise ParameterError(
                f"valve file {valve_csv}: its last t_s = {replay.t_s[-1]:g} s gives a replay of {duration:g} s, "
                f"more than {MAX_DURATION_S:g} s; give --duration (0, {MAX_DURATION_S:g}] s"
            )
    else:
        duration = float(duration_s)
    km = load_model(model_path, interface_stiffness_nm_rad=0.0 if detach_human else None)
    _check_duration(duration, sensors, km)
    key_qpos = km.model.key_qpos[km.key_home]
    q0, qh0 = float(key_qpos[km.knee_qpos]), float(key_qpos[km.human_qpos])
    from .rig import pressure_equilibrium

    xv0 = float(np.clip(replay.u[0], -km.hyd.valve_limit, km.hyd.valve_limit))
    p1, p2 = pressure_equilibrium(km.hyd, q0, xv0)
    config = {
        "valve": str(valve_csv),
        "duration_s": duration,
        "seed": seed,
        "q0_rad": q0,
        "qh0_rad": qh0,
        "detach_human": detach_human,
        "initial_pressures_pa": [p1, p2],
        "initial_spool": xv0,
        "sensors": sensors.__dict__.copy(),
    }
    with RunOutputs(out, sink, "replay", config) as outs:
        res = simulate(
            km,
            replay,
            Hold(qh0),
            duration_s=duration,
            sensors=sensors,
            seed=seed,
            q0_rad=q0,
            initial_act=(p1, p2, xv0),
            settle_s=0.0,  # open loop: the replay starts at the pressure equilibrium of u(0)
        )
        return write_outputs(
            command="replay",
            config=config,
            km=km,
            controller_config=replay.config_dict(),
            res=res,
            out_dir=out,
            sink=sink,
            recording_name=f"replay {Path(valve_csv).name}",
            outputs=outs,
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
