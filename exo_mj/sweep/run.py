"""Running a sweep: what is missing from ``DIR/results.csv`` goes to an executor, each finished
run is appended as it arrives, and a summary per controller closes the command."""

from __future__ import annotations

import itertools
import math
import sys
import time
from array import array
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, overload

import numpy as np

from ..parallel import Executor, check_executor_args, make_executor, run_jobs
from ..params import ParameterError
from ..runner import OutputWriteError, check_out_dir, prepare_out_dir
from .config import MAX_RUNS, RunSpec, SweepConfig
from .names import controller_label
from .results import (
    FINISHED,
    OUTPUT_ERROR,
    RESULTS_CSV,
    DirLock,
    ResultsFile,
    result_columns,
    run_id_int,
    run_id_str,
    sweep_rows,
)
from .worker import run_one


class RunIds(Sequence[str]):
    """Run ids (16 hex digits) held as 8-byte integers, read back as strings: a list of the
    strings would take about 75 B a run."""

    def __init__(self, ids: Iterable[str] = ()) -> None:
        self._ids = array("Q", (run_id_int(r) for r in ids))

    def append(self, rid: str) -> None:
        self._ids.append(run_id_int(rid))

    def __len__(self) -> int:
        return len(self._ids)

    @overload
    def __getitem__(self, i: int) -> str: ...
    @overload
    def __getitem__(self, i: slice) -> list[str]: ...
    def __getitem__(self, i: int | slice) -> str | list[str]:
        if isinstance(i, slice):
            return [run_id_str(n) for n in self._ids[i]]
        return run_id_str(self._ids[i])

    def __iter__(self) -> Iterator[str]:
        return (run_id_str(n) for n in self._ids)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, RunIds):
            return self._ids == other._ids
        if isinstance(other, Sequence) and not isinstance(other, str):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]  # mutable, like a list

    def __repr__(self) -> str:
        return f"RunIds({list(self)!r})"


@dataclass(frozen=True)
class SweepResult:
    """What a sweep did.  It holds no row: :meth:`iter_rows` and :attr:`rows` read this
    sweep's rows back from results.csv (as strings, in the sweep's run order)."""

    out_dir: Path
    total: int  #: runs in the sweep
    skipped: int  #: already in results.csv before this call
    ran: RunIds  #: run ids finished (recorded) by this call
    lost: int  #: runs not recorded because their worker died (redo with the same command)
    recorded: int  #: runs of this sweep in results.csv (completed or failed), counted at the end
    failed: int  #: of them, how many failed
    groups: tuple[dict[str, Any], ...]  #: :func:`summarize` of this sweep's rows
    wall_time_s: float
    run_ids: np.ndarray = field(repr=False, compare=False)  #: the sweep's run ids (uint64), in run order

    @property
    def complete(self) -> bool:
        return self.recorded == self.total

    @property
    def exit_code(self) -> int:
        """0: every run recorded and completed; 1: a run failed or is missing."""
        return 0 if self.complete and self.failed == 0 else 1

    def iter_rows(self) -> Iterator[dict[str, str]]:
        """This sweep's rows of results.csv, one at a time, as the file is now (the last row of
        a run recorded twice; see :func:`exo_mj.sweep.results.sweep_rows`)."""
        return sweep_rows(self.out_dir / RESULTS_CSV, self.run_ids)

    @property
    def rows(self) -> list[dict[str, str]]:
        """:meth:`iter_rows` as a list, read from results.csv on each access (a few kB a row in
        memory: iterate :meth:`iter_rows` for a large sweep)."""
        return list(self.iter_rows())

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


def _specs(
    cfg: SweepConfig, model_sha256: str, nominal: tuple[dict[str, float], dict[str, str]] | None
) -> Callable[[], Iterator[RunSpec]]:
    """A fresh iterator over the sweep's runs (duplicates included) each time it is called:
    the runs are built as they are read, never held."""
    if nominal is None:
        return lambda: cfg.iter_runs(model_sha256)
    beliefs, source = nominal

    def with_nominal() -> Iterator[RunSpec]:
        for r in cfg.iter_runs(model_sha256):
            yield replace(r, beliefs=dict(beliefs), nominal_sha256=source["sha256"], nominal_path=source["path"])

    return with_nominal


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

    The parent's memory grows by a few 8-byte numbers per run, no more (no row, no run list):
    the runs are generated from ``cfg`` twice (once for their ids, which find duplicates and what
    results.csv already holds, once to submit them, at most a few at a time), a finished row
    goes to results.csv and nowhere else, and the summary is one pass over the file at the end.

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
        allow_large: run a sweep of more than MAX_RUNS runs (refused otherwise, before any
            run is built: a guard against a grid far larger than meant).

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
            "pass --allow-large to run it anyway (every run's id is computed before the first starts)"
        )
    check_out_dir(out_dir)
    km = load_model(model_path)  # fails early on a bad model; its hash enters the run ids
    out = prepare_out_dir(out_dir)  # only now: refused input leaves no directory behind
    specs = _specs(cfg, km.sha256, nominal)
    ids = np.fromiter((run_id_int(r.run_id) for r in specs()), dtype=np.uint64)
    first = np.sort(np.unique(ids, return_index=True)[1])  # where each run first comes
    run_ids = ids[first]  # the sweep's runs in order, duplicates merged
    is_first = np.zeros(len(ids), dtype=bool)
    is_first[first] = True
    del first
    total = len(run_ids)
    t0 = time.perf_counter()
    with DirLock(out):
        results = ResultsFile(out / RESULTS_CSV, result_columns(cfg.extra_names()))
        done = np.isin(ids, results.finished)
        del ids
        skipped = int(np.count_nonzero(done & is_first))
        todo_mask = is_first & ~done
        del done, is_first
        n_todo = int(np.count_nonzero(todo_mask))
        if max_runs is not None:
            n_todo = min(n_todo, max(0, max_runs))
        ran = RunIds()
        lost = 0
        try:
            if n_todo:
                ex = executor if executor is not None else make_executor(workers, scheduler)
                log(
                    f"sweep: {total} runs, {skipped} already in {out / RESULTS_CSV}, {n_todo} to run on {ex.describe()}"
                )
                model = None if model_path is None else str(model_path)
                todo = itertools.islice(itertools.compress(specs(), todo_mask), n_todo)
                lost = _execute(ex, todo, n_todo, results, cfg, out, model, ran, skipped, total, log)
            elif skipped == total:
                log(f"sweep: all {total} runs already in {out / RESULTS_CSV}")
        finally:
            results.close()
        groups = tuple(summarize(sweep_rows(out / RESULTS_CSV, run_ids)))
    res = SweepResult(
        out_dir=out,
        total=total,
        skipped=skipped,
        ran=ran,
        lost=lost,
        recorded=sum(g["completed"] + g["failed"] for g in groups),
        failed=sum(g["failed"] for g in groups),
        groups=groups,
        wall_time_s=time.perf_counter() - t0,
        run_ids=run_ids,
    )
    if lost:
        log(f"sweep: {lost} runs were not recorded (a worker process died); run the same command again to resume")
    return res


def _execute(
    ex: Executor,
    todo: Iterable[RunSpec],
    n_todo: int,
    results: ResultsFile,
    cfg: SweepConfig,
    out: Path,
    model_path: str | None,
    ran: RunIds,
    skipped: int,
    total: int,
    log: Callable[[str], None],
) -> int:
    """Run the ``n_todo`` runs of ``todo`` (read lazily) on ``ex`` (closed at the end),
    recording each finished run; returns the number lost to dead workers."""
    save_dir = str(out / "runs") if cfg.save_runs else None
    t0 = time.perf_counter()
    lost = 0

    def record(spec: RunSpec, row: dict) -> None:
        results.append({**spec.to_dict(), **row})
        ran.append(spec.run_id)
        n = skipped + len(ran)
        el = time.perf_counter() - t0
        eta = el / len(ran) * (n_todo - len(ran))
        nrms = row.get("f_hm_nrms")
        metric = f" f_hm_nrms={nrms:.4g}" if isinstance(nrms, float) and row["status"] == "completed" else ""
        err = f": {row['error'][:120]}" if row["status"] != "completed" else ""
        log(
            f"[{n}/{total}] {spec.run_id} {_label(spec, cfg.varied)}: {row['status']}{metric}{err} "
            f"({row['wall_time_s']:.2f} s; elapsed {el:.1f} s, eta {eta:.1f} s)"
        )

    def on_result(spec: RunSpec, row: dict) -> None:
        if row["status"] == OUTPUT_ERROR:  # a full disk is not the run's fault: stop, redo on resume
            raise OutputWriteError(f"sweep stopped: run {spec.run_id} could not save its files: {row['error']}")
        if row["status"] not in FINISHED:  # "interrupted": Ctrl-C reached the workers
            raise KeyboardInterrupt
        record(spec, row)

    def on_error(spec: RunSpec, exc: BaseException) -> None:
        nonlocal lost
        rid = spec.run_id
        if ex.run_fault(exc):
            error = " ".join(f"{type(exc).__name__}: {exc}".split())
            record(spec, {"run_id": rid, "status": "failed", "wall_time_s": math.nan, "error": error})
        else:
            lost += 1
            log(f"[lost] {rid} {_label(spec, cfg.varied)}: {type(exc).__name__}: {exc}")

    jobs = ((r, (r, model_path, save_dir)) for r in todo)  # the key is the run itself: no table of runs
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
    """Per controller: counts and min/median/max of the metric (f_hm_nrms; set1: track_err_rms_rad).

    One pass over ``rows`` (an iterator is read once, never held): per controller its counts
    and the finite metric values of its completed runs (8 B each, for the median).  The
    controllers come in the order of their first row; each one's metric follows that row's
    experiment.
    """
    groups: dict[str, dict[str, Any]] = {}
    for r in rows:
        ctrl = controller_label(r.get("high"), r["low"])
        g = groups.get(ctrl)
        if g is None:
            metric = "track_err_rms_rad" if r.get("experiment") == "set1" else "f_hm_nrms"
            g = groups[ctrl] = {"metric": metric, "completed": 0, "failed": 0, "values": array("d")}
        if r["status"] == "completed":
            g["completed"] += 1
            if math.isfinite(v := _num(r.get(g["metric"]))):
                g["values"].append(v)
        elif r["status"] == "failed":
            g["failed"] += 1
    out = []
    for ctrl, g in groups.items():
        vals = np.sort(np.frombuffer(g["values"], dtype=np.float64), kind="stable")
        n = len(vals)
        out.append(
            {
                "controller": ctrl,
                "metric": g["metric"],
                "completed": g["completed"],
                "failed": g["failed"],
                "min": float(vals[0]) if n else math.nan,
                "median": _median(vals) if n else math.nan,
                "max": float(vals[-1]) if n else math.nan,
            }
        )
    return out


def _median(s: np.ndarray) -> float:
    """The median of sorted values, as statistics.median computes it (the mean of the middle two)."""
    i = len(s) // 2
    return float(s[i]) if len(s) % 2 else (float(s[i - 1]) + float(s[i])) / 2


def render_summary(res: SweepResult) -> str:
    lines = [
        f"{res.recorded}/{res.total} runs in {res.out_dir / RESULTS_CSV} ({len(res.ran)} run now, "
        f"{res.skipped} from before, {res.failed} failed, {res.wall_time_s:.1f} s)"
    ]
    if res.groups:
        head = ("controller", "metric", "ok", "failed", "min", "median", "max")
        lines.append("{:<12} {:<18} {:>4} {:>6} {:>10} {:>10} {:>10}".format(*head))
        for g in res.groups:
            lines.append(
                f"{g['controller']:<12} {g['metric']:<18} {g['completed']:>4} {g['failed']:>6} "
                f"{g['min']:>10.4g} {g['median']:>10.4g} {g['max']:>10.4g}"
            )
    if res.failed:
        lines.append("failed runs: see the status and error columns of results.csv")
    if not res.complete:
        lines.append(f"{res.total - res.recorded} runs missing: run the same command again to resume")
    return "\n".join(lines)
