"""Sweeps: config validation, run ids, executors (process pool vs Dask), resume, failures, CLI.

Simulations are deterministic (same parameters and seeds → the same run, bit for bit), so
metrics from different executors or invocations are compared for exact equality.  Runs
are 0.5–1 s of simulated time to keep the module well under 40 s on two shared cores.
"""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from exo_mj.cli import main
from exo_mj.experiments import configure
from exo_mj.model import load_model
from exo_mj.params import ParameterError
from exo_mj.runner import RerunSink, run_experiment
from exo_mj.sweep import (
    METRIC_COLUMNS,
    RESULTS_CSV,
    load_sweep,
    parse_sweep,
    run_id,
    run_one,
    run_sweep,
    simulate_run,
)


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / RESULTS_CSV).open(newline="") as fh:
        return list(csv.DictReader(fh))


def _grid(duration_s: float, **grid) -> dict:
    return {"sweep": {"experiment": "set3", "duration_s": duration_s}, "grid": grid}


def test_sweep_run_equals_exo_mj_run_and_metric_columns(tmp_path):
    """A sweep point is the same simulation as `exo-mj run` with those settings (exact), for a
    cascade (Set3) and the Set1 tracker; every metric of run_metrics has a column."""
    for exp, low in (("set3", "c1"), ("set1", "c3")):
        cfg = parse_sweep({"sweep": {"experiment": exp, "duration_s": 0.5}, "fixed": {"low": low}})
        (params,) = cfg.runs(load_model().sha256)
        row = run_one(params)
        ref = run_experiment(
            configure(exp, low=low, duration_s=0.5), out_dir=tmp_path / exp, sink=RerunSink(enabled=False)
        )
        assert row["status"] == "completed", row["error"]
        assert set(ref["metrics"]) == set(METRIC_COLUMNS)
        for key, col in METRIC_COLUMNS.items():
            a, b = row[col], ref["metrics"][key]
            assert a == b or (math.isnan(a) and math.isnan(b)), (exp, key, a, b)


def test_plant_edits_reach_the_plant_not_the_controller():
    """valve_gain_scale multiplies both flow gains of the plant (exactly); with nominal =
    "baseline" the controller keeps the model's gains, with "plant" it gets the edited ones."""
    base = load_model().hyd
    for nominal, expect_scaled in (("baseline", False), ("plant", True)):
        cfg = parse_sweep(
            {
                "sweep": {"experiment": "set3", "duration_s": 0.05, "nominal": nominal},
                "fixed": {"valve_gain_scale": 1.25, "hyd_bulk_modulus_pa": 9e8},
            }
        )
        (params,) = cfg.runs("x")
        km, ctrl, _, res = simulate_run(params)
        assert res.status == "completed"
        assert km.hyd.flow_gain_1 == base.flow_gain_1 * 1.25 and km.hyd.flow_gain_2 == base.flow_gain_2 * 1.25
        assert km.hyd.bulk_modulus_pa == 9e8
        nom = ctrl.motion_loop.nominal
        assert nom.flow_gain_1 == (km.hyd.flow_gain_1 if expect_scaled else base.flow_gain_1)
        assert nom.bulk_modulus_pa == 8.7e7  # the controller's own belief θ̂8, never the plant's


def test_valve_datasheet_entries_and_derived_coefficients_are_sweepable():
    """On the data-sheet model a sweep may set a data-sheet entry (the rated flow: the flow gain
    follows, k = Q_r/sqrt(dp_r/2), exact) and a derived coefficient (the null leakage: it
    replaces the derivation, exact), each a plant edit only."""
    cfg = parse_sweep(
        {
            "sweep": {"experiment": "set3", "duration_s": 0.05},
            "fixed": {"valve_rated_flow_m3_s": 8e-5, "hyd_null_leakage_m3_s_pa": 1e-13},
        }
    )
    (params,) = cfg.runs("x")
    km, ctrl, _, res = simulate_run(params)
    assert res.status == "completed"
    assert km.hyd.flow_gain_1 == 8e-5 / math.sqrt(km.valve_sheet.rated_dp_pa / 2)
    assert km.hyd.null_leakage_m3_s_pa == 1e-13


def test_random_mode_is_seeded_prefix_stable_and_in_bounds():
    """Same seed → same runs; more samples keep the first ones; adding a parameter leaves the
    others' draws unchanged; every draw lies in its range; each sample meets every grid point."""

    def doc(samples, extra=None):
        rnd = {
            "hyd_bulk_modulus_pa": {"dist": "loguniform", "low": 3e8, "high": 1.4e9},
            "payload_kg": {"dist": "uniform", "low": 0.0, "high": 1.72},
            "human_seed": {"dist": "integers", "low": 0, "high": 9},
            **(extra or {}),
        }
        return {
            "sweep": {"experiment": "set3", "duration_s": 1.0, "mode": "random", "samples": samples, "seed": 7},
            "grid": {"low": ["c1", "c3"]},
            "random": rnd,
        }

    a, b = parse_sweep(doc(5)).runs("x"), parse_sweep(doc(5)).runs("x")
    assert a == b and len(a) == 10
    assert parse_sweep(doc(8)).runs("x")[:10] == a
    c = parse_sweep(doc(5, {"k1_per_s": {"dist": "uniform", "low": 10.0, "high": 30.0}})).runs("x")
    assert [r.plant["hyd_bulk_modulus_pa"] for r in c] == [r.plant["hyd_bulk_modulus_pa"] for r in a]
    for r in a:
        assert 3e8 <= r.plant["hyd_bulk_modulus_pa"] <= 1.4e9 and 0.0 <= r.plant["payload_kg"] <= 1.72
        assert r.human_seed in range(10) and r.noise_seed == r.human_seed
        assert r.run_id == run_id(r.params())
    assert [r.low for r in a[:2]] == ["c1", "c3"] and a[0].plant["payload_kg"] == a[1].plant["payload_kg"]


def test_dask_local_cluster_matches_process_pool(tmp_path):
    """(1) 4 runs × 1 s on a Dask LocalCluster (2 worker processes, 1 thread each) give the
    same ids, statuses and metric values as on the local process pool: exactly equal, since
    each run is deterministic wherever it executes."""
    distributed = pytest.importorskip("distributed")
    cfg = parse_sweep(_grid(1.0, low=["c1", "c3"], payload_kg=[0.0, 1.72]))
    pool = run_sweep(cfg, tmp_path / "pool", workers=2, log=None)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = run_sweep(cfg, tmp_path / "dask", scheduler=cluster.scheduler_address, log=None)
    assert pool.exit_code == dask.exit_code == 0 and len(pool.ran) == len(dask.ran) == 4
    a = {r["run_id"]: r for r in _rows(tmp_path / "pool")}
    b = {r["run_id"]: r for r in _rows(tmp_path / "dask")}
    assert a.keys() == b.keys() and len(a) == 4
    for rid in a:
        assert a[rid]["status"] == b[rid]["status"] == "completed"
        for col in METRIC_COLUMNS.values():
            assert a[rid][col] == b[rid][col], (rid, col)  # the repr of the float: bit-exact
        assert math.isfinite(float(a[rid]["f_hm_nrms"]))


def test_resume_runs_only_missing_ids(tmp_path):
    """(2) A sweep stopped after 2 of 4 runs, with a torn half-written row at the end of
    results.csv (what a crash mid-write leaves), resumes: the second call runs exactly the 2
    missing ids, the first rows stay byte for byte, and each id is in the file once."""
    cfg = parse_sweep(_grid(0.5, human_seed=[0, 1, 2, 3]))
    all_ids = [r.run_id for r in cfg.runs(load_model().sha256)]
    first = run_sweep(cfg, tmp_path, workers=2, max_runs=2, log=None)
    assert len(first.ran) == 2 and not first.complete and first.exit_code == 1
    path = tmp_path / RESULTS_CSV
    before = path.read_bytes()
    with path.open("ab") as fh:
        fh.write(b"deadbeefdeadbeef,compl")  # torn row, no newline
    second = run_sweep(cfg, tmp_path, workers=2, log=None)
    assert sorted(second.ran) == sorted(set(all_ids) - set(first.ran))
    assert second.skipped == 2 and second.complete and second.exit_code == 0
    assert path.read_bytes().startswith(before)
    ids = [r["run_id"] for r in _rows(tmp_path)]
    assert sorted(ids) == sorted(all_ids)  # each exactly once, the torn row gone
    third = run_sweep(cfg, tmp_path, workers=2, log=None)
    assert third.ran == [] and third.skipped == 4


def test_failed_run_is_recorded_and_the_others_complete(tmp_path):
    """(3) One grid value out of range (k1 = −1 1/s; ForceLoop needs k1 > 0) fails its runs
    with the range in the error; the other runs complete; failures are not retried."""
    cfg = parse_sweep(_grid(0.5, k1_per_s=[20.0, -1.0], human_seed=[0, 1]))
    res = run_sweep(cfg, tmp_path, workers=2, log=None)
    assert res.complete and res.failed == 2 and res.exit_code == 1
    for r in _rows(tmp_path):
        if float(r["k1_per_s"]) < 0:
            assert r["status"] == "failed"
            assert "k1_per_s = -1.0 is out of range" in r["error"] and "\n" not in r["error"]
            assert r["f_hm_nrms"] == ""
        else:
            assert r["status"] == "completed" and r["error"] == "" and math.isfinite(float(r["f_hm_nrms"]))
    assert run_sweep(cfg, tmp_path, workers=2, log=None).ran == []
    assert "failed" in res.summary() and "farc+c3" in res.summary()


@pytest.mark.parametrize(
    "text, message",
    [
        ('[sweep]\nexperiment = "set3"\n[grid\n', "is not valid TOML"),
        ('[sweep]\nexperiment = "set3"\n[grid]\npaylod_kg = [1.0]\n', "'paylod_kg' in [grid]; valid: run"),
        ('[sweep]\nexperiment = "set3"\n[grid]\npayload_kg = 1.0\n', "[grid] payload_kg must be a non-empty list"),
        ('[sweep]\nexperiment = "set3"\nsamples = 3\n', 'given but mode = "grid"'),
        ('[sweep]\nexperiment = "set3"\n[fixed]\nlow = "c2"\ngamma2_per_s2 = 1.0\n', "fixed by the controller name"),
        ('[sweep]\nexperiment = "set9"\n', "unknown experiment 'set9'"),
    ],
)
def test_cli_bad_toml_is_one_line_exit_2(tmp_path, capsys, text, message):
    """(4) Bad TOML or a bad entry: exit 2, one line on stderr naming the problem, no run."""
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code = main(["sweep", str(cfg), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("exo-mj: error: ") and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out" / RESULTS_CSV).exists()


def test_cli_runs_and_resumes(tmp_path, capsys):
    """CLI end to end: progress on stderr, summary on stdout, exit 0; again: nothing to run."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.5\n[grid]\nlow = ["c1", "c3"]\n')
    out = tmp_path / "out"
    code = main(["sweep", str(cfg), "--out", str(out), "--workers", "1"])
    io = capsys.readouterr()
    assert code == 0 and "[1/2]" in io.err and "[2/2]" in io.err
    assert "farc+c1" in io.out and "farc+c3" in io.out and "median" in io.out
    assert main(["sweep", str(cfg), "--out", str(out)]) == 0
    assert "all 2 runs already" in capsys.readouterr().err
    assert len(_rows(out)) == 2


def test_ctrl_c_keeps_finished_runs_and_resume_completes(tmp_path):
    """SIGINT to the process group (as a terminal sends it) mid-sweep: exit 130, every row
    written is whole, and the same command then completes with each id once."""
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 10.0\n[grid]\nhuman_seed = [0, 1, 2, 3, 4, 5]\n')
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "exo_mj.cli", "sweep", str(cfg), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and (not (out / RESULTS_CSV).exists() or len(_rows(out)) < 1):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr  # workers ignore SIGINT; the parent stops them
    done = _rows(out)
    assert 1 <= len(done) < 6 and all(r["status"] == "completed" for r in done)
    assert (out / RESULTS_CSV).read_bytes().endswith(b"\n")
    assert subprocess.run(argv, capture_output=True, timeout=60).returncode == 0
    ids = [r["run_id"] for r in _rows(out)]
    assert len(ids) == len(set(ids)) == 6
    assert [r["run_id"] for r in _rows(out)[: len(done)]] == [r["run_id"] for r in done]


def test_load_sweep_example_file():
    """examples/sweep.toml parses: 8 samples × 3 controllers."""
    cfg = load_sweep(Path(__file__).resolve().parents[1] / "examples" / "sweep.toml")
    runs = cfg.runs("x")
    assert len(runs) == 24 and {r.low for r in runs} == {"c1", "c2", "c3"}
    with pytest.raises(ParameterError, match="valve_gain_scale or hyd_flow_gain"):
        parse_sweep({"sweep": {"experiment": "set3"}, "fixed": {"valve_gain_scale": 1.0, "hyd_flow_gain_1": 1e-8}})


def test_shared_model_is_reused_until_the_file_changes(tmp_path):
    """Sweep workers take plants from load_model_shared: the same object for the same file
    and edits, a new one for other edits or an edited file, and each equal to load_model's."""
    from exo_mj.model import DEFAULT_MODEL_PATH, load_model_shared

    path = tmp_path / "knee.xml"
    path.write_text(DEFAULT_MODEL_PATH.read_text())
    a = load_model_shared(path, payload_kg=1.0)
    assert load_model_shared(path, payload_kg=1.0) is a
    b = load_model_shared(path, payload_kg=2.0)
    assert b is not a and b.mech.payload_kg == 2.0
    assert a.mech == load_model(path, payload_kg=1.0).mech
    path.write_text(path.read_text().replace('stiffness="40"', 'stiffness="41"'))
    c = load_model_shared(path, payload_kg=1.0)
    assert c is not a and c.sha256 != a.sha256 and c.mech.interface_stiffness_nm_rad == 41.0


def _nominal_file(path: Path, j_kgm2: float = 0.05, beta_pa: float = 2e8) -> Path:
    """A hand-written identified nominal (schema exo_mj.nominal/1), values away from the paper's."""
    import json

    est = {"J_kgm2": j_kgm2, "gravity_nm": 3.0, "damping_nms": 0.2, "coulomb_nm": 0.05, "bulk_modulus_pa": beta_pa}
    doc = {
        "schema": "exo_mj.nominal/1",
        "estimates": {k: {"value": v, "ci95": [v, v], "truth": v} for k, v in est.items()},
    }
    path.write_text(json.dumps(doc))
    return path


def test_sweep_nominal_file_reaches_runs_ids_and_outputs(tmp_path, capsys):
    """`exo-mj sweep --nominal FILE`: every run's controller starts from the file's θ̂(0) (the same
    run as `exo-mj run --nominal`, exactly), results.csv says which nominal, saved runs record
    controller.nominal_source, and the run ids differ from the paper-nominal sweep's."""
    import hashlib
    import json

    nom = _nominal_file(tmp_path / "nominal.json")
    sha = hashlib.sha256(nom.read_bytes()).hexdigest()
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.5\nsave_runs = true\n[grid]\nhuman_seed = [0, 1]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(cfg), "--out", str(out), "--workers", "1", "--nominal", str(nom)]) == 0
    rows = _rows(out)
    assert [r["nominal_source"] for r in rows] == [sha, sha]
    saved = json.loads((out / "runs" / rows[0]["run_id"] / "result.json").read_text())["controller"]
    assert saved["nominal_source"] == {"path": str(nom.resolve()), "sha256": sha}
    assert saved["nominal"]["bulk_modulus_pa"] == 2e8
    assert saved["nominal"]["inv_inertia_1_kg_m2"] == pytest.approx(1 / 0.05, rel=1e-12)
    ref = tmp_path / "ref"
    assert main(["run", "--experiment", "set3", "--duration", "0.5", "--seed", rows[0]["human_seed"], "--no-rrd",
                 "--nominal", str(nom), "--out", str(ref)]) == 0  # fmt: skip
    metrics = json.loads((ref / "result.json").read_text())["metrics"]
    assert float(rows[0]["f_hm_nrms"]) == metrics["f_hm_nrms"]
    paper = tmp_path / "paper"
    assert main(["sweep", str(cfg), "--out", str(paper), "--workers", "1"]) == 0
    assert {r["nominal_source"] for r in _rows(paper)} == {"paper"}
    assert not {r["run_id"] for r in rows} & {r["run_id"] for r in _rows(paper)}
    assert float(_rows(paper)[0]["f_hm_nrms"]) != float(rows[0]["f_hm_nrms"])
