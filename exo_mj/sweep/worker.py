"""One sweep run, in a worker process: build it from its :class:`RunSpec`, simulate, and
return its results.csv row.

Plant edits change the plant only: by default (``nominal = "baseline"``) the controller's
NominalModel keeps the geometry and valve of the unedited model (what the designer's data
sheets say), so a valve-gain sweep tests robustness to a valve the controller does not know;
``nominal = "plant"`` builds it from each edited plant instead.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

from ..experiments import build_experiment, configure
from ..metrics import run_metrics
from ..model import load_model_shared
from ..params import SensorParams
from ..runner import RerunSink, RunOutputs, write_outputs
from ..sim import simulate
from .config import RunSpec
from .results import METRIC_COLUMNS, OUTPUT_ERROR

# MuJoCo's actuator callbacks are process-global (HydraulicPlugin allows one at a time), so
# runs that share a process (a Dask worker with several threads) take turns.
_PROCESS_LOCK = threading.Lock()


def simulate_run(spec: RunSpec, model_path: str | Path | None = None, *, record_poses: bool = False):
    """Build plant, controller and human motion of one run and simulate, as
    exo_mj.runner.run_experiment does for the same experiment (same result, bit for bit).

    Plant edits go through load_model (MjSpec); ``valve_gain_scale`` multiplies both flow
    gains of the model.  The controller's NominalModel takes its geometry and valve fields
    (NominalModel.from_hydraulics) from the unedited model (``nominal = "baseline"``) or
    from the edited plant (``"plant"``); its θ̂(0) beliefs never follow the plant and are
    set as controller gains.

    Returns (km, controller, ExperimentConfig, SimResult).  Raises what configure,
    load_model and make_controller raise for invalid values.
    """
    hyd = dict(spec.plant)
    payload = hyd.pop("payload_kg", None)
    stiffness = hyd.pop("interface_stiffness_nm_rad", None)
    scale = hyd.pop("valve_gain_scale", None)  # what remains are the model's <numeric> names
    cfg = configure(
        spec.experiment,
        high=spec.high,
        low=spec.low,
        payload_kg=payload,
        duration_s=spec.duration_s,
        seed=spec.human_seed,
        human_model=spec.human_model,
    )
    base = load_model_shared(model_path)
    if scale is not None:
        hyd["hyd_flow_gain_1"] = base.hyd.flow_gain_1 * scale
        hyd["hyd_flow_gain_2"] = base.hyd.flow_gain_2 * scale
    sensors = SensorParams()
    km, controller, human = build_experiment(
        cfg,
        model_path=model_path,
        sensors=sensors,
        interface_stiffness_nm_rad=stiffness,
        hyd_overrides=hyd,
        gains={**spec.beliefs, **spec.gains},  # an identified θ̂(0), then the sweep's own gains
        nominal_hyd=base.hyd if spec.nominal == "baseline" else None,
        shared_model=True,
    )
    res = simulate(
        km,
        controller,
        human,
        duration_s=cfg.duration_s,
        sensors=sensors,
        seed=spec.noise_seed,
        record_poses=record_poses,
    )
    return km, controller, cfg, res


def run_one(spec: RunSpec, model_path: str | None = None, save_dir: str | None = None) -> dict[str, Any]:
    """One sweep run, in a worker: never raises for a bad run, returns its results.csv row.

    Status is "completed", "failed" (an exception, or the plant diverged; ``error`` says why),
    "interrupted" (Ctrl-C reached the worker; not recorded, so the run is redone on resume) or
    "output_error" (its saved files could not be written, e.g. a full disk: the sweep stops
    and the run is redone on resume, never recorded as failed).
    ``save_dir``: also write ``save_dir/<run_id>/{result.json,timeseries.csv,run.rrd}``.
    """
    row: dict[str, Any] = {"run_id": spec.run_id, "status": "failed", "error": "", "wall_time_s": math.nan}
    t0 = time.perf_counter()
    try:
        with _PROCESS_LOCK:
            km, controller, cfg, res = simulate_run(spec, model_path, record_poses=save_dir is not None)
            status, message = res.status, res.message
            if save_dir is not None and status != "interrupted":
                out = Path(save_dir) / spec.run_id
                config = {**cfg.to_dict(), "sweep_run": spec.to_dict()}
                with RunOutputs(out, RerunSink(), "sweep", config) as outs:
                    payload = write_outputs(
                        command="sweep",
                        config=config,
                        km=km,
                        controller_config={**controller.config_dict(), "nominal_source": spec.nominal_source()},
                        res=res,
                        out_dir=out,
                        sink=RerunSink(),
                        recording_name=f"sweep {spec.run_id}",
                        outputs=outs,
                    )
                status, message = payload["status"], payload["message"]
                if "write_error" in payload["outputs"]:
                    status = OUTPUT_ERROR
        metrics = run_metrics(res.trajectory, km.hyd.valve_limit, km.hyd.cavitation_pa, km.q_range_rad)
        row.update({METRIC_COLUMNS[k]: v for k, v in metrics.items() if k in METRIC_COLUMNS})
        row.update(status=status, error="" if status == "completed" else message, wall_time_s=res.wall_time_s)
    except OSError as exc:  # the run's own files could not be written (a full disk): not the run's fault
        row.update(status=OUTPUT_ERROR, error=f"{type(exc).__name__}: {exc}", wall_time_s=time.perf_counter() - t0)
    except Exception as exc:  # a bad value for this run: record it, the sweep goes on
        row.update(error=f"{type(exc).__name__}: {exc}", wall_time_s=time.perf_counter() - t0)
    row["error"] = " ".join(str(row["error"]).split())  # one line
    return row
