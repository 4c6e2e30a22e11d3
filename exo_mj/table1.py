"""Reproduce the paper's Table 1: seven closed-loop runs, in parallel, one recording each.

Over several seeds (``seeds`` > 1) every row runs once per human-motion seed s = seed, seed+1,
…, and every row of one seed shares that seed's human motion and sensor noise: the rows are
paired.  Each row then reports the mean and sample sd of its index over the seeds and its
ratio to FDRC+C1 as the geometric mean of the per-seed ratios with a 95 % Student-t interval
on their logs (:func:`exo_mj.stats.paired_log_ratio`); two rows differ significantly only if
the paired interval of their ratio excludes 1.  The first seed's runs are written where a
one-seed table writes them (DIR/<row>/, DIR/<row>.rrd) and give the row's single-run keys;
the other seeds write DIR/seed_<s>/<row>/ without a recording.
"""

from __future__ import annotations

import itertools
import math
import sys
import time
from pathlib import Path
from typing import Any

from .experiments import TABLE1, Table1Row, configure
from .files import DirLock, DirLockedError, atomic_write_text
from .human import check_human_model
from .model import load_model
from .parallel import LocalExecutor, check_workers, run_jobs
from .params import ParameterError
from .record import write_result_json
from .runner import OutputError, RerunSink, check_out_dir, prepare_out_dir, run_experiment
from .stats import mean_sd, paired_log_ratio

BASELINE_KEY = "set2_fdrc_c1"  #: the row every ratio is taken to (FDRC+C1, the paper's normalisation)


def _run_row(
    row: Table1Row,
    out_dir: str,
    model_path: str | None,
    duration_s: float | None,
    seed: int,
    nominal=None,
    human_model: str = "motion",
    first_seed: bool = True,
) -> dict:
    cfg = configure(
        row.experiment,
        high=row.high,
        low=row.low,
        payload_kg=row.payload_kg,
        duration_s=duration_s,
        seed=seed,
        human_model=human_model,
    )
    out = Path(out_dir) if first_seed else Path(out_dir) / f"seed_{seed}"
    sink = RerunSink(rrd_path=out / f"{row.key}.rrd") if first_seed else RerunSink(enabled=False)
    res = run_experiment(
        cfg,
        out_dir=out / row.key,
        model_path=model_path,
        sink=sink,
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
        "rrd": str(out / f"{row.key}.rrd") if first_seed else None,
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


def row_statistics(runs: dict[tuple[str, int], dict], seeds: list[int]) -> tuple[dict[str, dict], list[dict]]:
    """The seed statistics of every row and the paired comparison of every pair of rows.

    ``runs[(row key, seed)]`` are the row dicts of :func:`_run_row`; only completed runs count,
    and a pair of rows is compared on the seeds where both completed.  Returns ({row key:
    {sim_nrms_mean, sim_nrms_sd, n_seeds, ratio_to_fdrc_c1, ratio_to_fdrc_c1_ci95,
    sim_nrms_per_seed}}, [{a, b, ratio, ci95, n_seeds, significant}] for a before b in TABLE1).
    """

    def index(key: str) -> list[float]:
        vals = []
        for sd in seeds:
            r = runs.get((key, sd))
            vals.append(r["sim_nrms"] if r is not None and r["status"] == "completed" else math.nan)
        return vals

    per_row = {row.key: index(row.key) for row in TABLE1}
    stats: dict[str, dict] = {}
    base = per_row[BASELINE_KEY]
    for row in TABLE1:
        mean, sd, n = mean_sd(per_row[row.key])
        pr = paired_log_ratio(per_row[row.key], base)
        stats[row.key] = {
            "sim_nrms_mean": mean,
            "sim_nrms_sd": sd,
            "n_seeds": n,
            "ratio_to_fdrc_c1": pr.ratio,
            "ratio_to_fdrc_c1_ci95": [pr.lo, pr.hi],
            "sim_nrms_per_seed": per_row[row.key],
        }
    comparisons = []
    for a, b in itertools.combinations([row.key for row in TABLE1], 2):
        pr = paired_log_ratio(per_row[a], per_row[b])
        comparisons.append(
            {"a": a, "b": b, "ratio": pr.ratio, "ci95": [pr.lo, pr.hi], "n_seeds": pr.n, "significant": pr.significant}
        )
    return stats, comparisons


def _name(r: dict[str, Any]) -> str:
    return f"{r['high'].upper()}+{r['low'].upper()} ({r['set'].capitalize()})"


def render_seed_markdown(rows: list[dict[str, Any]], comparisons: list[dict[str, Any]], seeds: list[int]) -> str:
    """The seed statistics of Table 1 and the paired comparisons of its rows (markdown)."""
    lines = [
        "",
        f"Over {len(seeds)} seeds ({seeds[0]}–{seeds[-1]}), paired: every row of a seed shares its human motion "
        "and sensor noise. Ratio: geometric mean of the per-seed ratios to FDRC+C1, 95 % t-interval on their logs.",
        "",
        "| row | n | mean ‖F_hm‖_nrms | sd | sim / FDRC+C1 | 95 % CI | paper / FDRC+C1 |",
        "|---|---:|---:|---:|---:|---|---:|",
    ]
    base_pap = TABLE1[0].paper_nrms
    for r in rows:
        lo, hi = r["ratio_to_fdrc_c1_ci95"]
        lines.append(
            f"| {_name(r)} | {r['n_seeds']} | {r['sim_nrms_mean']:.4f} | {r['sim_nrms_sd']:.4f} "
            f"| {r['ratio_to_fdrc_c1']:.3f} | [{lo:.3f}, {hi:.3f}] | {r['paper_nrms'] / base_pap:.3f} |"
        )
    names = {r["key"]: _name(r) for r in rows}
    lines += [
        "",
        "Paired comparisons (a / b; significant: the 95 % interval excludes 1):",
        "",
        "| a | b | a / b | 95 % CI | n | significant |",
        "|---|---|---:|---|---:|---|",
    ]
    for c in comparisons:
        if c["a"] in names and c["b"] in names:
            lo, hi = c["ci95"]
            lines.append(
                f"| {names[c['a']]} | {names[c['b']]} | {c['ratio']:.3f} | [{lo:.3f}, {hi:.3f}] | {c['n_seeds']} "
                f"| {'yes' if c['significant'] else 'no'} |"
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
    human_model: str = "motion",
    seeds: int = 1,
) -> dict[str, Any]:
    """Run the seven rows in parallel and write DIR/table1.md, DIR/table1.json and DIR/<row>.rrd.

    ``nominal``: an identified θ̂(0) for every row's controller (see runner.run_experiment);
    ``human_model``: the human limb of every row (exo_mj.human.HUMAN_MODELS); ``seeds``: run
    every row for the human-motion seeds seed … seed + seeds − 1 (module docstring), all jobs
    through one process pool.  Every row gains the keys of :func:`row_statistics`; with one
    seed the others are those of the single run, as before.

    On Ctrl-C (exo_mj.parallel's policy) the rows that were running stop and write their
    partial runs; table1.json (``"interrupted": true``) and table1.md list every row that
    returned, and KeyboardInterrupt is raised again.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ParameterError(f"seeds = {seeds!r} must be a whole number >= 1")
    check_human_model(human_model)
    n = check_workers(workers or None)
    check_out_dir(out_dir)
    load_model(model_path)  # a bad model or duration is refused here, before DIR is created
    first = TABLE1[0]
    configure(first.experiment, high=first.high, low=first.low, payload_kg=first.payload_kg, duration_s=duration_s)
    out = prepare_out_dir(out_dir)
    try:
        with DirLock(out):  # each row's directory is locked by its own run
            return _run_rows(out, n, model_path, duration_s, seed, nominal, human_model, seeds)
    except DirLockedError as exc:
        raise OutputError(str(exc)) from None


def _clear_older(out: Path) -> None:
    """Remove an older table's files, so none can be mistaken for this one's (a row that does
    not run this time, after Ctrl-C, leaves no file of the older table behind)."""
    write_result_json(out / "table1.json", {"rows": [], "interrupted": False, "status": "running"})
    (out / "table1.md").unlink(missing_ok=True)
    row_dirs = [out] + sorted(out.glob("seed_*"))  # the first seed's rows, then the other seeds'
    for row in TABLE1:
        (out / f"{row.key}.rrd").unlink(missing_ok=True)
        for base in row_dirs:
            for name in ("result.json", "timeseries.csv"):
                (base / row.key / name).unlink(missing_ok=True)


def _run_rows(out: Path, n: int, model_path, duration_s, seed, nominal, human_model, seeds) -> dict[str, Any]:
    _clear_older(out)
    t0 = time.perf_counter()
    seed_list = [seed + i for i in range(seeds)]
    runs: dict[tuple[str, int], dict] = {}
    interrupted = False
    base_args = (str(out), None if model_path is None else str(model_path), duration_s)
    jobs = [
        ((row.key, sd), (row, *base_args, sd, nominal, human_model, sd == seed)) for sd in seed_list for row in TABLE1
    ]

    def show(key: tuple[str, int], r: dict) -> None:
        runs[key] = r
        label = key[0] if seeds == 1 else f"{key[0]} seed {key[1]}"
        print(
            f"[{len(runs)}/{len(jobs)}] {label}: sim nrms {r['sim_nrms']:.4f} "
            f"(paper {r['paper_nrms']:.4f}) {r['status']} at {time.perf_counter() - t0:.1f} s",
            file=sys.stderr,
            flush=True,
        )

    with LocalExecutor(min(n, len(jobs))) as pool:
        try:
            run_jobs(pool, _run_row, jobs, show)
        except KeyboardInterrupt:
            interrupted = True
    stats, comparisons = row_statistics(runs, seed_list)
    rows = [{**runs[(r.key, seed)], **stats[r.key]} for r in TABLE1 if (r.key, seed) in runs]
    table = {"rows": rows, "interrupted": interrupted, "wall_time_s": time.perf_counter() - t0}
    if seeds > 1:
        table.update(seeds=seed_list, comparisons=comparisons, ratio_interval="t on per-seed log ratios")
    table["human_model"] = human_model
    write_result_json(out / "table1.json", table)
    text = render_markdown(rows)
    if seeds > 1:
        text += render_seed_markdown(rows, comparisons, seed_list)
    atomic_write_text(out / "table1.md", text)
    if interrupted:
        raise KeyboardInterrupt
    return table
