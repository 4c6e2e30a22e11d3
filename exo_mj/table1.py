"""Reproduce the paper's Table 1: seven closed-loop runs, in parallel, one recording each."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from .experiments import TABLE1, Table1Row, configure
from .files import DirLock, DirLockedError, atomic_write_text
from .model import load_model
from .parallel import LocalExecutor, check_workers, run_jobs
from .record import write_result_json
from .runner import OutputError, RerunSink, check_out_dir, prepare_out_dir, run_experiment


def _run_row(
    row: Table1Row, out_dir: str, model_path: str | None, duration_s: float | None, seed: int, nominal=None
) -> dict:
    cfg = configure(
        row.experiment, high=row.high, low=row.low, payload_kg=row.payload_kg, duration_s=duration_s, seed=seed
    )
    out = Path(out_dir)
    res = run_experiment(
        cfg,
        out_dir=out / row.key,
        model_path=model_path,
        sink=RerunSink(rrd_path=out / f"{row.key}.rrd"),
        command="table1",
        nominal=nominal,
    )
    return {
        "set": row.experiment,
        "high": row.high,
        "low": row.low,
        "payload_kg": row.payload_kg,
        "key": row.key,
        "sim_nrms": res["metrics"]["f_hm_nrms"],
        "paper_nrms": row.paper_nrms,
        "sim_nrms_human": res["metrics"]["f_hm_nrms_human"],
        "qdot_err_rms": res["metrics"]["qdot_err_rms"],
        "f_hm_rms": res["metrics"]["f_hm_rms"],
        "qdot_rms": res["metrics"]["qdot_rms"],
        "track_err_rms_rad": res["metrics"]["track_err_rms_rad"],
        "status": res["status"],
        "message": res["message"],
        "result": str(out / row.key / "result.json"),
        "rrd": str(out / f"{row.key}.rrd"),
    }


def render_markdown(rows: list[dict[str, Any]]) -> str:
    """Simulated vs paper Table 1; ratios to the FDRC+C1 row are unit-free and comparable."""
    base_sim = next((r["sim_nrms"] for r in rows if r["key"] == "set2_fdrc_c1"), float("nan"))
    base_pap = TABLE1[0].paper_nrms
    lines = [
        "| row | paper ‖F_hm‖_nrms | sim ‖F_hm‖_nrms [N·m·s/rad] | paper / FDRC+C1 | sim / FDRC+C1 "
        "| sim rms F_hm / rms q̇_h | sim rms F_hm [N·m] | sim rms q̇ [rad/s] | sim rms (q̇ − q̇_h) [rad/s] "
        "| sim rms z2 [rad] | status |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        name = f"{r['high'].upper()}+{r['low'].upper()} ({r['set'].capitalize()})"
        lines.append(
            f"| {name} | {r['paper_nrms']:.4f} | {r['sim_nrms']:.4f} | {r['paper_nrms'] / base_pap:.3f} "
            f"| {r['sim_nrms'] / base_sim:.3f} | {r['sim_nrms_human']:.4f} | {r['f_hm_rms']:.4f} "
            f"| {r['qdot_rms']:.4f} | {r['qdot_err_rms']:.4f} | {r['track_err_rms_rad']:.2e} | {r['status']} |"
        )
    return "\n".join(lines) + "\n"


def run_table1(
    out_dir: str | Path,
    *,
    model_path: str | Path | None = None,
    duration_s: float | None = None,
    seed: int = 0,
    workers: int | None = None,
    nominal: tuple[dict[str, float], dict[str, str]] | None = None,
) -> dict[str, Any]:
    """Run the seven rows in parallel and write DIR/table1.md, DIR/table1.json and DIR/<row>.rrd.

    ``nominal``: an identified θ̂(0) for every row's controller (see runner.run_experiment).

    On Ctrl-C (exo_mj.parallel's policy) the rows that were running stop and write their
    partial runs; table1.json (``"interrupted": true``) and table1.md list every row that
    returned, and KeyboardInterrupt is raised again.
    """
    n = check_workers(workers or None)
    check_out_dir(out_dir)
    load_model(model_path)  # a bad model or duration is refused here, before DIR is created
    first = TABLE1[0]
    configure(first.experiment, high=first.high, low=first.low, payload_kg=first.payload_kg, duration_s=duration_s)
    out = prepare_out_dir(out_dir)
    try:
        with DirLock(out):  # each row's directory is locked by its own run
            return _run_rows(out, n, model_path, duration_s, seed, nominal)
    except DirLockedError as exc:
        raise OutputError(str(exc)) from None


def _clear_older(out: Path) -> None:
    """Remove an older table's files, so none can be mistaken for this one's (a row that does
    not run this time, after Ctrl-C, leaves no file of the older table behind)."""
    write_result_json(out / "table1.json", {"rows": [], "interrupted": False, "status": "running"})
    (out / "table1.md").unlink(missing_ok=True)
    for row in TABLE1:
        (out / f"{row.key}.rrd").unlink(missing_ok=True)
        for name in ("result.json", "timeseries.csv"):
            (out / row.key / name).unlink(missing_ok=True)


def _run_rows(out: Path, n: int, model_path, duration_s, seed, nominal) -> dict[str, Any]:
    _clear_older(out)
    t0 = time.perf_counter()
    done: dict[str, dict] = {}
    interrupted = False
    args = (str(out), None if model_path is None else str(model_path), duration_s, seed, nominal)

    def show(key: str, r: dict) -> None:
        done[key] = r
        print(
            f"[{len(done)}/{len(TABLE1)}] {key}: sim nrms {r['sim_nrms']:.4f} "
            f"(paper {r['paper_nrms']:.4f}) {r['status']} at {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    with LocalExecutor(min(n, len(TABLE1))) as pool:
        try:
            run_jobs(pool, _run_row, [(row.key, (row, *args)) for row in TABLE1], show)
        except KeyboardInterrupt:
            interrupted = True
    rows = [done[r.key] for r in TABLE1 if r.key in done]
    table = {"rows": rows, "interrupted": interrupted, "wall_time_s": time.perf_counter() - t0}
    write_result_json(out / "table1.json", table)
    atomic_write_text(out / "table1.md", render_markdown(rows))
    if interrupted:
        raise KeyboardInterrupt
    return table
