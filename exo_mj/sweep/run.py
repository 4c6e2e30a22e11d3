"""Running a sweep: what is missing from ``DIR/results.csv`` goes to an executor, each finished
run is appended as it arrives, and a summary per controller closes the command."""

from __future__ import annotations

import math
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ..parallel import Executor, check_executor_args, make_executor, run_jobs
from ..params import ParameterError
from ..runner import OutputWriteError, check_out_dir, prepare_out_dir
from .config import MAX_RUNS, RunSpec, SweepConfig
from .names import controller_label
from .results import FINISHED, OUTPUT_ERROR, RESULTS_CSV, DirLock, ResultsFile, result_columns
from .worker import run_one


@dataclass
class SweepResult:
    """What a sweep did; ``rows`` are this sweep's rows of results.csv (as strings)."""

    out_dir: Path
    total: int  #: runs in the sweep
    skipped: int  #: already in results.csv before this call
    ran: list[str]  #: run ids finished (recorded) by this call
    lost: int  #: runs not recorded because their worker died (redo with the same command)
    rows: list[dict[str, str]]
    wall_time_s: float

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)

    @property
    def complete(self) -> bool:
        return len(self.rows) == self.total

    @property
    def exit_code(self) -> int:
        """0: every run recorded and completed; 1: a run failed or is missing."""
        return 0 if self.complete and self.failed == 0 else 1

    def summary(self) -> str:
        return render_summary(self)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _label(spec: RunSpec, varied: Iterable[str]) -> str:
    params = spec.params()
    shown = [
        f"{n}={params[n]:.4g}" if isinstance(params[n], float) else f"{n}={params[n]}"
        for n in varied
        if n not in ("high", "low")
    ]
    return " ".join([controller_label(spec.high, spec.low), *shown])


def run_sweep(
    cfg: SweepConfig,
    out_dir: str | Path,
    *,
    model_path: str | Path | None = None,
    workers: int | None = None,
    scheduler: Any = None,
    executor: Executor | None = None,
    max_runs: int | None = None,
    log: Callable[[str], None] | None = _stderr,
    nominal: tuple[dict[str, float], dict[str, str]] | None = None,
    allow_large: bool = False,
) -> SweepResult:
    """Run every run of ``cfg`` not yet in ``DIR/results.csv``; append each as it finishes.

    Args:
        cfg: the sweep (:func:`exo_mj.sweep.load_sweep`).
        out_dir: DIR; ``results.csv`` (and ``runs/`` with save_runs) go there.
        model_path: MJCF file (default: the embedded model); its sha256 is part of each run id.
        workers: local processes (default: CPU count); or
        scheduler: a Dask scheduler address, scheduler file or ``distributed.Client``; or
        executor: any :class:`exo_mj.parallel.Executor` (e.g. ``DaskExecutor(client)`` of a
            dask-jobqueue cluster); run_sweep closes it (a DaskExecutor leaves a Client it was given open).
        max_runs: run at most this many of the missing runs, then stop (for tests and trials).
        log: progress lines ("[12/40] …"); None for silence.
        nominal: an identified θ̂(0) for every run's controller, as
            :func:`exo_mj.identify.load_nominal` returns it; its sha256 enters each run id and
            the ``nominal_source`` column ("paper" without one).
        allow_large: run a sweep of more than MAX_RUNS runs (refused otherwise, before anything
            is built: its run list alone would take about 1 kB per run).

    Raises:
        KeyboardInterrupt: after Ctrl-C, once every finished run is recorded (exo_mj.parallel's policy).
    """
    from ..model import load_model

    log = log or (lambda _m: None)
    if executor is not None and (workers is not None or scheduler is not None):
        raise ParameterError("give an executor, or workers / scheduler, not both")
    if executor is None:
        check_executor_args(workers, scheduler)
    if cfg.size() > MAX_RUNS and not allow_large:
        raise ParameterError(
            f"{cfg.source}: the sweep has {cfg.size():,} runs, more than {MAX_RUNS:,}; "
            "pass --allow-large to run it anyway (about 1 kB of memory per run before the first starts)"
        )
    check_out_dir(out_dir)
    km = load_model(model_path)  # fails early on a bad model; its hash enters the run ids
    out = prepare_out_dir(out_dir)  # only now: refused input leaves no directory behind
    runs = cfg.runs(km.sha256)
    if nominal is not None:
        beliefs, source = nominal
        runs = [
            replace(r, beliefs=dict(beliefs), nominal_sha256=source["sha256"], nominal_path=source["path"])
            for r in runs
        ]
    ids = {r.run_id for r in runs}
    t0 = time.perf_counter()
    with DirLock(out):
        results = ResultsFile(out / RESULTS_CSV, result_columns(cfg.extra_names()))
        done = {r["run_id"] for r in results.rows if r["status"] in FINISHED}
        todo = [r for r in runs if r.run_id not in done]
        if max_runs is not None:
            todo = todo[: max(0, max_runs)]
        skipped = len(ids & done)
        ran: list[str] = []
        lost = 0
        try:
            if todo:
                ex = executor if executor is not None else make_executor(workers, scheduler)
                log(
                    f"sweep: {len(runs)} runs, {skipped} already in {out / RESULTS_CSV}, "
                    f"{len(todo)} to run on {ex.describe()}"
                )
                model = None if model_path is None else str(model_path)
                lost = _execute(ex, todo, results, cfg, out, model, ran, skipped, len(runs), log)
            elif skipped == len(runs):
                log(f"sweep: all {len(runs)} runs already in {out / RESULTS_CSV}")
        finally:
            results.close()
    latest = {r["run_id"]: r for r in results.rows if r["run_id"] in ids and r["status"] in FINISHED}
    rows = [latest[r.run_id] for r in runs if r.run_id in latest]
    res = SweepResult(out, len(runs), skipped, ran, lost, rows, time.perf_counter() - t0)
    if lost:
        log(f"sweep: {lost} runs were not recorded (a worker process died); run the same command again to resume")
    return res


def _execute(
    ex: Executor,
    todo: list[RunSpec],
    results: ResultsFile,
    cfg: SweepConfig,
    out: Path,
    model_path: str | None,
    ran: list[str],
    skipped: int,
    total: int,
    log: Callable[[str], None],
) -> int:
    """Run ``todo`` on ``ex`` (closed at the end), recording each finished run; returns the
    number lost to dead workers."""
    save_dir = str(out / "runs") if cfg.save_runs else None
    by_id = {r.run_id: r for r in todo}
    t0 = time.perf_counter()
    lost = 0

    def record(spec: RunSpec, row: dict) -> None:
        results.append({**spec.to_dict(), **row})
        ran.append(spec.run_id)
        n = skipped + len(ran)
        el = time.perf_counter() - t0
        eta = el / len(ran) * (len(todo) - len(ran))
        nrms = row.get("f_hm_nrms")
        metric = f" f_hm_nrms={nrms:.4g}" if isinstance(nrms, float) and row["status"] == "completed" else ""
        err = f": {row['error'][:120]}" if row["status"] != "completed" else ""
        log(
            f"[{n}/{total}] {spec.run_id} {_label(spec, cfg.varied)}: {row['status']}{metric}{err} "
            f"({row['wall_time_s']:.2f} s; elapsed {el:.1f} s, eta {eta:.1f} s)"
        )

    def on_result(rid: str, row: dict) -> None:
        if row["status"] == OUTPUT_ERROR:  # a full disk is not the run's fault: stop, redo on resume
            raise OutputWriteError(f"sweep stopped: run {rid} could not save its files: {row['error']}")
        if row["status"] not in FINISHED:  # "interrupted": Ctrl-C reached the workers
            raise KeyboardInterrupt
        record(by_id[rid], row)

    def on_error(rid: str, exc: BaseException) -> None:
        nonlocal lost
        if ex.run_fault(exc):
            error = " ".join(f"{type(exc).__name__}: {exc}".split())
            record(by_id[rid], {"run_id": rid, "status": "failed", "wall_time_s": math.nan, "error": error})
        else:
            lost += 1
            log(f"[lost] {rid} {_label(by_id[rid], cfg.varied)}: {type(exc).__name__}: {exc}")

    jobs = ((r.run_id, (r, model_path, save_dir)) for r in todo)
    try:
        run_jobs(ex, run_one, jobs, on_result, on_error)
    except KeyboardInterrupt:
        ex.close(cancel=True)
        log(f"sweep: interrupted; {skipped + len(ran)} of {total} runs are in results.csv — run again to resume")
        raise
    except BaseException as exc:
        ex.close(cancel=True)
        if isinstance(exc, OutputWriteError):
            log(f"sweep: stopped; {skipped + len(ran)} of {total} runs are in results.csv — free space and run again")
        raise
    ex.close()
    return lost


# --------------------------------------------------------------------------- summary


def _num(s: str) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return math.nan


def summarize(rows: Iterable[Mapping[str, str]]) -> list[dict[str, Any]]:
    """Per controller: counts and min/median/max of the metric (f_hm_nrms; set1: track_err_rms_rad)."""
    groups: dict[str, list[Mapping[str, str]]] = {}
    for r in rows:
        groups.setdefault(controller_label(r.get("high"), r["low"]), []).append(r)
    out = []
    for ctrl, rs in groups.items():
        metric = "track_err_rms_rad" if rs[0].get("experiment") == "set1" else "f_hm_nrms"
        vals = sorted(v for r in rs if r["status"] == "completed" and math.isfinite(v := _num(r.get(metric))))
        out.append(
            {
                "controller": ctrl,
                "metric": metric,
                "completed": sum(r["status"] == "completed" for r in rs),
                "failed": sum(r["status"] == "failed" for r in rs),
                "min": vals[0] if vals else math.nan,
                "median": statistics.median(vals) if vals else math.nan,
                "max": vals[-1] if vals else math.nan,
            }
        )
    return out


def render_summary(res: SweepResult) -> str:
    lines = [
        f"{len(res.rows)}/{res.total} runs in {res.out_dir / RESULTS_CSV} ({len(res.ran)} run now, "
        f"{res.skipped} from before, {res.failed} failed, {res.wall_time_s:.1f} s)"
    ]
    groups = summarize(res.rows)
    if groups:
        head = ("controller", "metric", "ok", "failed", "min", "median", "max")
        lines.append("{:<12} {:<18} {:>4} {:>6} {:>10} {:>10} {:>10}".format(*head))
        for g in groups:
            lines.append(
                f"{g['controller']:<12} {g['metric']:<18} {g['completed']:>4} {g['failed']:>6} "
                f"{g['min']:>10.4g} {g['median']:>10.4g} {g['max']:>10.4g}"
            )
    if res.failed:
        lines.append("failed runs: see the status and error columns of results.csv")
    if not res.complete:
        lines.append(f"{res.total - len(res.rows)} runs missing: run the same command again to resume")
    return "\n".join(lines)
