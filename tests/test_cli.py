"""End-to-end: the CLI, its outputs, bad input, divergence, Ctrl-C and payload edits."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import default_xml, set_numeric

from exo_mj.cli import main
from exo_mj.record import read_rrd_scalars, read_timeseries_csv


def _run(argv, capsys):
    """Run the CLI in-process; returns (exit code, stdout, stderr)."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse errors
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _rerun_binary() -> str | None:
    cand = Path(sys.executable).parent / "rerun"
    return str(cand) if cand.exists() else shutil.which("rerun")


def test_run_writes_result_csv_and_rrd(tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, _ = _run(["run", "--experiment", "set3", "--duration", "1.5", "--out", str(out)], capsys)
    assert code == 0
    res = json.loads((out / "result.json").read_text())
    assert res["schema"] == "exo_mj.result/1"
    assert res["status"] == "completed" and res["command"] == "run"
    assert res["config"]["high"] == "farc" and res["config"]["low"] == "c3"
    for key in ("f_hm_nrms", "f_hm_rms", "qdot_rms", "track_err_rms_rad", "track_err_max_rad", "final_theta_hat_2"):
        assert np.isfinite(res["metrics"][key])
    for key in ("J_kgm2", "gravity_nm", "damping_nms", "coulomb_nm", "interface_stiffness", "hyd_bulk_modulus_pa"):
        assert key in res["plant"]
    assert len(res["model"]["sha256"]) == 64
    csv = read_timeseries_csv(out / "timeseries.csv")
    assert list(csv)[:9] == ["t_s", "q_rad", "qdot_rad_s", "qh_rad", "f_hm", "p1_pa", "p2_pa", "u", "q_ref_rad"]
    assert csv["t_s"].size == 150
    # Metric recomputed from the CSV (ground truth) equals the reported one to 1e-12.
    nrms = np.sqrt(np.mean(csv["f_hm"] ** 2)) / np.sqrt(np.mean(csv["qdot_rad_s"] ** 2))
    assert res["metrics"]["f_hm_nrms"] == pytest.approx(nrms, rel=1e-12)

    # The recording holds exactly the CSV's values at the CSV's times (float64 stored; times
    # are int64 ns, so 1e-9 s).
    scalars = read_rrd_scalars(out / "run.rrd")
    for column, entity in (
        ("q_rad", "joint/q"),
        ("f_hm", "interaction/f_hm"),
        ("p1_pa", "hydraulics/p1"),
        ("ctrl_theta_hat_2", "adaptation/theta_hat_2"),
        ("ctrl_z2", "errors/z2"),
    ):
        t, v = scalars[entity]
        np.testing.assert_allclose(t, csv["t_s"], atol=1e-9, rtol=0)
        np.testing.assert_array_equal(v, csv[column])
    rerun = _rerun_binary()
    if rerun:
        proc = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "--experiment", "set9"], "invalid choice: 'set9'"),
        (["run", "--experiment", "set2", "--low", "c7"], "invalid choice: 'c7'"),
        (["run", "--experiment", "set2", "--high", "pid"], "invalid choice: 'pid'"),
        (["run", "--experiment", "set2", "--model", "/no/such/model.xml"], "model file not found"),
        (["run", "--experiment", "set4", "--payload-kg", "-1"], "payload -1.0 kg is invalid"),
        (["run", "--experiment", "set2", "--duration", "0"], "duration 0.0 s is invalid"),
        (["run", "--experiment", "set2", "--duration", "-3"], "duration -3.0 s is invalid"),
        (["run", "--experiment", "set1", "--high", "farc"], "takes no --high"),
    ],
)
def test_bad_input_gives_one_line_error(argv, message, tmp_path, capsys):
    code, _, err = _run(argv + ["--out", str(tmp_path / "o")], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err


def test_malformed_xml_and_unwritable_out(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text(default_xml()[:200])
    code, _, err = _run(["run", "--experiment", "set2", "--model", str(bad), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "malformed" in err and len(err.strip().splitlines()) == 1
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    code, _, err = _run(["run", "--experiment", "set2", "--out", str(blocker / "sub")], capsys)
    assert code == 2 and "cannot write to output directory" in err


def test_diverging_run_reports_time_and_state_and_keeps_outputs(tmp_path, write_model, capsys):
    """A 5000 N·m/rad human spring deflected 1 rad (keyframe) against a closed valve
    compresses chamber 1 past a 4.7 MPa rating: the replay is declared diverged, exits 1,
    names time and state, and still writes its partial outputs."""
    xml = set_numeric(default_xml(), "hyd_max_pressure_pa", "4.7e6")
    xml = xml.replace('stiffness="40" springlength="0"', 'stiffness="5000" springlength="0"')
    xml = xml.replace('<key name="home" qpos="0 0"', '<key name="home" qpos="0 1.0"')
    model = write_model(xml)
    valve = tmp_path / "closed.csv"
    valve.write_text("t_s,u\n0.0,0.0\n")
    out = tmp_path / "div"
    argv = ["replay", "--valve", str(valve), "--model", str(model), "--duration", "2", "--out", str(out)]
    code, _, err = _run(argv, capsys)
    assert code == 1
    assert "diverged at t =" in err and "P1 =" in err
    res = json.loads((out / "result.json").read_text())
    assert res["status"] == "failed" and "diverged" in res["message"]
    n = read_timeseries_csv(out / "timeseries.csv")["t_s"].size
    assert 0 < n < 200
    assert (out / "run.rrd").stat().st_size > 0


def test_payload_flag_equals_edited_model(tmp_path, write_model):
    """--payload-kg 1.72 (MjSpec edit) and a copy of the XML with mass 1.72 give the same run,
    bit for bit."""
    from exo_mj.experiments import configure
    from exo_mj.runner import RerunSink, run_experiment

    xml = default_xml().replace(
        '<inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>',
        '<inertial pos="0 0 0" mass="1.72" diaginertia="0 0 0"/>',
    )
    edited = write_model(xml)
    cfg_flag = configure("set3", payload_kg=1.72, duration_s=2.0)
    cfg_file = configure("set3", duration_s=2.0)
    r1 = run_experiment(cfg_flag, out_dir=tmp_path / "flag", sink=RerunSink(enabled=False))
    r2 = run_experiment(cfg_file, out_dir=tmp_path / "file", model_path=edited, sink=RerunSink(enabled=False))
    assert r1["plant"]["payload_kg"] == r2["plant"]["payload_kg"] == 1.72
    a = read_timeseries_csv(tmp_path / "flag" / "timeseries.csv")
    b = read_timeseries_csv(tmp_path / "file" / "timeseries.csv")
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


def test_replay_holds_valve_samples(tmp_path, capsys):
    valve = tmp_path / "valve.csv"
    valve.write_text("t_s,u\n0.0,0.0\n0.2,0.1\n0.5,-0.1\n")
    out = tmp_path / "rp"
    code, _, _ = _run(["replay", "--valve", str(valve), "--duration", "0.8", "--out", str(out), "--no-rrd"], capsys)
    assert code == 0
    csv = read_timeseries_csv(out / "timeseries.csv")
    expected = np.where(csv["t_s"] < 0.2 - 1e-9, 0.0, np.where(csv["t_s"] < 0.5 - 1e-9, 0.1, -0.1))
    np.testing.assert_array_equal(csv["u"], expected)
    assert np.ptp(csv["q_rad"]) > 0.01
    bad = tmp_path / "bad.csv"
    bad.write_text("time,cmd\n0,1\n")
    code, _, err = _run(["replay", "--valve", str(bad), "--out", str(out)], capsys)
    assert code == 2 and "t_s,u" in err


def test_ctrl_c_flushes_partial_outputs(tmp_path):
    """SIGINT mid-run: exit 130, result.json says "interrupted", the CSV and the .rrd hold the
    rows simulated so far.  A 600 s run takes only a few seconds, so the signal is sent a
    moment after result.json says "running" (the loop starts about a second later), and again
    later if the first one came before the loop or after its end."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for attempt, wait_s in enumerate((1.0, 0.5, 1.5, 2.5)):
        out = tmp_path / f"int{attempt}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "exo_mj.cli", "run", "--experiment", "set2", "--duration", "600", "--out", str(out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None:
            try:
                if json.loads((out / "result.json").read_text())["status"] == "running":
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.02)
        time.sleep(wait_s)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
        if proc.returncode == 130 and (out / "timeseries.csv").exists():
            break
    assert proc.returncode == 130, stderr
    res = json.loads((out / "result.json").read_text())
    assert res["status"] == "interrupted"
    n = read_timeseries_csv(out / "timeseries.csv")["t_s"].size
    assert 0 < n < 60000
    assert res["run"]["samples"] == n
    assert read_rrd_scalars(out / "run.rrd")["joint/q"][0].size == n
    assert "interrupted" in stderr


def test_bench_reports_ratios():
    """Structure and sanity only (speed is measured by the benchmark, not asserted)."""
    from exo_mj.bench import run_bench

    out = run_bench(seconds=0.2, repeats=1, sweep_runs=2, sweep_duration_s=0.2, sweep_repeats=1)
    for key in ("raw_us_per_step", "plant_us_per_step", "closed_loop_us_per_step"):
        assert out[key] > 0
    assert out["plant_vs_raw"] == pytest.approx(out["plant_us_per_step"] / out["raw_us_per_step"])


def test_human_motion_is_selectable(tmp_path, capsys):
    """--human picks the intent model; the config records it and q_h follows it exactly
    (the sum of sines starts at rest at 0.4 rad: q_h(0.01) − q_h(0) = Σ A·(cos ωt − 1))."""
    out = tmp_path / "h"
    code, _, _ = _run(
        ["run", "--experiment", "set2", "--human", "sum_of_sines", "--duration", "1", "--no-rrd", "--out", str(out)],
        capsys,
    )
    assert code == 0
    res = json.loads((out / "result.json").read_text())
    assert res["config"]["human_kind"] == "sum_of_sines" and res["config"]["human"]["kind"] == "sum_of_sines"
    qh = read_timeseries_csv(out / "timeseries.csv")["qh_rad"]
    dq = sum(a * (np.cos(2 * np.pi * f * 0.01) - 1) for a, f in ((0.25, 0.15), (0.1, 0.4)))
    assert qh[0] == pytest.approx(0.4, abs=1e-12)
    assert qh[1] - qh[0] == pytest.approx(dq, rel=1e-9)
    code, _, err = _run(["run", "--experiment", "set2", "--human", "dance", "--out", str(out)], capsys)
    assert code == 2 and "invalid choice: 'dance'" in err


def test_delay_and_sensor_options(tmp_path, capsys):
    """--delay-samples 2: the acting command u is the controller's command of two samples
    earlier (exactly; 0 before); --sensor changes the encoder, visible as its quantum."""
    out = tmp_path / "d"
    argv = [
        "run",
        "--experiment",
        "set3",
        "--duration",
        "1",
        "--no-rrd",
        "--delay-samples",
        "2",
        "--sensor",
        "encoder_counts_per_rev=512",
        "--out",
        str(out),
    ]
    code, _, _ = _run(argv, capsys)
    assert code == 0
    csv = read_timeseries_csv(out / "timeseries.csv")
    np.testing.assert_array_equal(csv["u"][2:], csv["ctrl_u"][:-2])
    # The first two acting commands were computed in the settling pre-roll: nonzero, and saturated
    # like any other.
    assert all(abs(csv["u"][i]) <= 1.0 for i in (0, 1))
    quantum = 2 * np.pi / 512
    np.testing.assert_allclose(csv["meas_q_rad"] / quantum, np.round(csv["meas_q_rad"] / quantum), atol=1e-9)
    res = json.loads((out / "result.json").read_text())
    assert res["config"]["delay_samples"] == 2 and res["config"]["sensors"]["encoder_counts_per_rev"] == 512


def test_bench_target_lines_judge_each_bound():
    """Each target is judged against its own bound and direction; unmeasured ones are left out."""
    from exo_mj.bench import target_lines

    lines = target_lines(
        {"closed_loop_vs_raw": 1.31, "sweep_speedup_2_workers": 1.8, "recording_overhead": float("nan")}
    )
    assert lines == [
        "closed loop vs raw mj_step: 1.31 (target <= 1.3) NOT met",
        "sweep speed-up with 2 workers: 1.8 (target >= 1.8) met",
    ]
