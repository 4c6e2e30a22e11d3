"""Fault injection on single runs: concurrent runs on one --out, SIGTERM and Ctrl-C, a full disk,
--rrd on the run's own files, a dead viewer, bad input that must leave nothing behind.

Subprocess tests poll for the state they need (a "running" result.json, a worker process)
instead of sleeping a fixed time, so they hold on a loaded machine and stay a few seconds long.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from exo_mj import signals
from exo_mj.cli import EXIT_WRITE_ERROR, main
from exo_mj.files import DirLock
from exo_mj.model import DEFAULT_MODEL_PATH
from exo_mj.record import read_timeseries_csv

PY = [sys.executable, "-m", "exo_mj.cli"]


def _status(out: Path) -> str | None:
    try:
        return json.loads((out / "result.json").read_text())["status"]
    except (OSError, ValueError, KeyError):
        return None


def _wait_for(predicate, timeout_s: float = 60.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _older_run(out: Path) -> None:
    """Files of an older, completed run that a new run must not leave beside its own."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps({"schema": "exo_mj.result/1", "status": "completed"}))
    (out / "timeseries.csv").write_text("t_s,q_rad\n0,0\n")
    (out / "run.rrd").write_bytes(b"OLD RECORDING")


def _one_line(err: str) -> bool:
    return len(err.strip().splitlines()) == 1 and "Traceback" not in err


# --------------------------------------------------------------------------- lock


def test_second_command_on_a_locked_out_is_refused_and_touches_nothing(tmp_path, capsys):
    out = tmp_path / "same"
    _older_run(out)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with DirLock(out):  # as a first run holds it
        code = main(["run", "--experiment", "set3", "--duration", "0.5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "another exo-mj command is writing to" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".exo_mj.lock"} == {
        k: v for k, v in before.items() if k != ".exo_mj.lock"
    }


def test_two_concurrent_runs_one_refused_the_other_whole(tmp_path):
    """The issue's reproduction: two `exo-mj run` on one --out at the same time.  The first is a
    long run (stopped with SIGTERM afterwards), so the second surely starts while it runs."""
    out = tmp_path / "same"
    # A 600 s run takes seconds at the default step; at a 1/16 ms step it takes long enough for
    # the second command to start while it runs on any machine.
    slow = tmp_path / "slow.xml"
    slow.write_text(DEFAULT_MODEL_PATH.read_text().replace('timestep="0.001"', 'timestep="0.0000625"'))
    first = subprocess.Popen([*PY, "run", "--experiment", "set3", "--duration", "600", "--no-rrd",
                              "--model", str(slow), "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    _wait_for(lambda: _status(out) == "running", what="the first run to start")
    second = subprocess.run([*PY, "run", "--experiment", "set3", "--duration", "0.5", "--seed", "1", "--no-rrd",
                             "--out", str(out)], capture_output=True, text=True, timeout=120)  # fmt: skip
    first.send_signal(signal.SIGTERM)
    first_rc = first.wait(timeout=120)
    assert second.returncode == 2 and _one_line(second.stderr), second.stderr
    assert first_rc == 143, first.stderr.read()
    doc = json.loads((out / "result.json").read_text())
    assert doc["status"] == "interrupted" and doc["config"]["seed"] == 0
    assert b"\0" not in (out / "timeseries.csv").read_bytes()
    assert read_timeseries_csv(out / "timeseries.csv")["t_s"].size == doc["run"]["samples"]


# --------------------------------------------------------------------------- signals


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_stop_signal_mid_run_marks_partial_outputs(tmp_path, sig, code):
    """SIGTERM (batch schedulers, timeout, docker stop) is handled like Ctrl-C: the partial run
    is written and marked interrupted, exit 128 + signal; no file of the older run survives."""
    out = tmp_path / "x"
    for wait_s in (0.5, 2.0, 5.0):  # until the signal lands inside the loop (set-up can be slow under load)
        _older_run(out)
        proc = subprocess.Popen([*PY, "run", "--experiment", "set3", "--duration", "600", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        _wait_for(lambda: _status(out) == "running", what="the run to start")
        time.sleep(wait_s)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == code, err
        assert "Traceback" not in err
        doc = json.loads((out / "result.json").read_text())
        assert doc["status"] == "interrupted"
        assert (out / "run.rrd").exists() == (out / "timeseries.csv").exists()
        assert not (out / "run.rrd").exists() or (out / "run.rrd").read_bytes() != b"OLD RECORDING"
        if (out / "timeseries.csv").exists():
            break
    ts = read_timeseries_csv(out / "timeseries.csv")
    assert 0 < ts["t_s"].size == doc["run"]["samples"] < 60000  # partial, whole rows
    assert not list(out.glob(".*.tmp"))


def test_stop_signal_before_the_loop_leaves_interrupted_result(tmp_path):
    """A stop request while the command still imports and builds (before the loop can catch
    it): exit 130, one line, and result.json says interrupted instead of the older run's."""
    out = tmp_path / "x"
    _older_run(out)
    proc = subprocess.Popen([*PY, "run", "--experiment", "set3", "--duration", "1", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    time.sleep(0.6)  # the interpreter is up (site imported); the run has not started yet
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the machine ran the whole 1 s run within 0.6 s: nothing to interrupt")
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert _status(out) == "interrupted"
    assert not (out / "run.rrd").exists() or (out / "run.rrd").read_bytes() != b"OLD RECORDING"


def test_deferred_records_a_stop_request_instead_of_raising():
    with signals.handled():
        with signals.deferred() as arrived:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)  # the handler runs between bytecodes
        assert arrived == [signal.SIGTERM]
        assert signals.stop_exit_code() == 143
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)


def test_held_finishes_the_block_then_acts_on_the_stop_request():
    """signals.held (around numba's compiler, which swallows a KeyboardInterrupt raised in its
    callbacks): a stop request inside the block lets the block finish, then raises."""
    done = []
    with signals.handled():
        with pytest.raises(KeyboardInterrupt):
            with signals.held():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)  # the handler runs between bytecodes
                done.append(True)
        assert done == [True] and signals.stop_exit_code() == 143
        with signals.held():  # no request: no exception
            done.append(True)
    assert done == [True, True]


# --------------------------------------------------------------------------- full disk


def test_full_disk_on_the_csv_one_line_exit_74_result_says_failed(tmp_path, capsys, monkeypatch):
    """ENOSPC while the CSV is written (simulated: the writer raises it): one line, exit 74,
    result.json status failed with the reason, no cut CSV, no temporary file left."""
    import exo_mj.record as record

    def full(traj, path):
        Path(path).write_bytes(b"t_s,q")  # a partial write, then the error
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(record, "write_timeseries_csv", full)
    out = tmp_path / "o"
    code = main(["run", "--experiment", "set3", "--duration", "0.5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_WRITE_ERROR and _one_line(err) and "No space left on device" in err
    doc = json.loads((out / "result.json").read_text())
    assert doc["status"] == "failed" and "No space left" in doc["outputs"]["write_error"]
    assert not (out / "timeseries.csv").exists() and not list(out.glob(".*.tmp"))


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return res.returncode == 0


def test_full_disk_on_a_real_64k_tmpfs(tmp_path):
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, "64k"):
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN); the ENOSPC path is covered by the simulated test")
    try:
        res = subprocess.run([*PY, "run", "--experiment", "set3", "--duration", "2", "--out", str(mnt / "o")],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
        assert res.returncode == EXIT_WRITE_ERROR and _one_line(res.stderr), res.stderr
        assert _status(mnt / "o") in ("failed", "running")  # "running" only if even result.json did not fit
        assert not list((mnt / "o").glob(".*.tmp"))
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


# --------------------------------------------------------------------------- --rrd and bad input


@pytest.mark.parametrize("target", ["timeseries.csv", "result.json", ".exo_mj.lock", "."])
def test_rrd_may_not_name_the_runs_own_outputs(tmp_path, capsys, target):
    out = tmp_path / "o"
    code = main(["run", "--experiment", "set3", "--duration", "0.5", "--out", str(out), "--rrd", str(out / target)])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "--rrd" in err
    assert not out.exists()  # refused before anything was created


def test_rrd_directory_is_refused_before_simulating(tmp_path, capsys):
    d = tmp_path / "adir"
    d.mkdir()
    t0 = time.perf_counter()
    code = main(["run", "--experiment", "set3", "--duration", "30", "--out", str(tmp_path / "o"), "--rrd", str(d)])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "is a directory" in err
    assert time.perf_counter() - t0 < 5.0  # a 30 s simulation was not run first


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--gain", "k1_per_s=inf"], "not a finite number"),
        (["--gain", "no_such_gain=1"], "no_such_gain"),
        (["--payload-kg", "1e300"], "valid range is [0, 200] kg"),
        (["--sensor", "sample_time_s=0.0001"], "whole multiple"),
    ],
)
def test_rejected_input_is_one_line_and_leaves_no_directory(tmp_path, capsys, argv, needle):
    out = tmp_path / "never"
    try:
        code = main(["run", "--experiment", "set3", "--duration", "0.5", *argv, "--out", str(out)])
    except SystemExit as exc:  # argparse's own refusal (in-process main re-raises it)
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and needle in err, err
    assert not out.exists()


def test_replay_far_last_time_names_the_valve_file(tmp_path, capsys):
    valve = tmp_path / "v.csv"
    valve.write_text("t_s,u\n0,0\n1e9,0\n")
    code = main(["replay", "--valve", str(valve), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "last t_s = 1e+09 s" in err and "--duration" in err
    assert "None" not in err


def test_unbounded_range_is_written_open():
    from exo_mj.params import Range

    assert Range(0.0, lo_open=True).describe() == "(0, inf)"
    assert Range(0.0, 1.0).describe() == "[0, 1]"


def test_bench_json_directory_refused_before_the_bench(tmp_path, capsys):
    t0 = time.perf_counter()
    code = main(["bench", "--json", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "is a directory" in err
    assert time.perf_counter() - t0 < 2.0


# --------------------------------------------------------------------------- viewer


def test_dead_viewer_costs_a_warning_not_the_run(tmp_path, capsys):
    out = tmp_path / "o"
    t0 = time.perf_counter()
    code = main(["run", "--experiment", "set3", "--duration", "0.5", "--out", str(out),
                 "--connect", "rerun+http://127.0.0.1:1/proxy"])  # fmt: skip
    wall = time.perf_counter() - t0
    err = capsys.readouterr().err
    doc = json.loads((out / "result.json").read_text())
    assert code == 0 and doc["status"] == "completed"
    assert "recording was not sent to the viewer" in err and "127.0.0.1:1" in doc["outputs"]["rerun"]["error"]
    assert (out / "timeseries.csv").is_file()
    assert wall < 20.0  # simulation and files a few seconds at most, the dead viewer nothing


# --------------------------------------------------------------------------- file modes


def test_output_files_get_ordinary_permissions(tmp_path):
    """result.json, timeseries.csv, run.rrd and a sweep's results.csv: 0o666 less the umask."""
    from exo_mj.files import _default_mode

    out = tmp_path / "o"
    assert main(["run", "--experiment", "set3", "--duration", "0.2", "--out", str(out)]) == 0
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.2\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "sw"), "--workers", "1"]) == 0
    for p in (out / "result.json", out / "timeseries.csv", out / "run.rrd", tmp_path / "sw" / "results.csv"):
        assert (p.stat().st_mode & 0o777) == _default_mode(), p


def test_spawn_without_a_display_is_a_quick_warning(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's (DISPLAY / WAYLAND_DISPLAY)")
    out = tmp_path / "o"
    t0 = time.perf_counter()
    code = main(["run", "--experiment", "set3", "--duration", "0.3", "--out", str(out), "--spawn"])
    err = capsys.readouterr().err
    assert code == 0 and "no display" in err and _status(out) == "completed"
    assert time.perf_counter() - t0 < 20.0


# --------------------------------------------------------------------------- MJCF checks


def _edited_model(tmp_path: Path, pattern: str, new: str) -> Path:
    """The default MJCF with the first match of the regex ``pattern`` replaced by ``new``."""
    import re

    from exo_mj.model import load_spec

    _, src, _ = load_spec(None)
    text, n = re.subn(pattern, new, Path(src).read_text(), count=1)
    assert n == 1, pattern
    p = tmp_path / "edited.xml"
    p.write_text(text)
    return p


def test_negative_hmi_stiffness_in_the_mjcf_is_refused(tmp_path, capsys):
    model = _edited_model(tmp_path, r'(<fixed name="hmi"[^>]*?) stiffness="[^"]*"', r'\1 stiffness="-40"')
    code = main(["run", "--experiment", "set3", "--duration", "0.3", "--model", str(model),
                 "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "stiffness = -40" in err
    assert not (tmp_path / "o").exists()


def test_coarse_timestep_runs_with_a_warning(tmp_path, capsys):
    from exo_mj.params import TESTED_TIMESTEP_MAX_S

    model = _edited_model(tmp_path, r'timestep="[^"]*"', 'timestep="0.002"')
    assert 0.002 > TESTED_TIMESTEP_MAX_S
    code = main(["run", "--experiment", "set3", "--duration", "0.3", "--model", str(model),
                 "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    doc = json.loads((tmp_path / "o" / "result.json").read_text())
    assert code == 0 and "coarser than" in err
    assert any("timestep 0.002 s" in w for w in doc["warnings"])


# --------------------------------------------------------------------------- table1 and identify


def _sigterm_when_running(argv: list[str], run_dir: Path) -> subprocess.CompletedProcess:
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: _status(run_dir) == "running", what=f"{run_dir}/result.json to say running")
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def test_sigterm_stops_table1_like_ctrl_c(tmp_path):
    out = tmp_path / "t1"
    res = _sigterm_when_running([*PY, "table1", "--duration", "600", "--workers", "1", "--out", str(out)],
                                out / "set2_fdrc_c1")  # fmt: skip
    assert res.returncode == 143 and "Traceback" not in res.stderr, res.stderr
    table = json.loads((out / "table1.json").read_text())
    assert table["interrupted"] is True
    assert _status(out / "set2_fdrc_c1") == "interrupted"


def test_sigterm_stops_identify_and_leaves_no_nominal(tmp_path):
    out = tmp_path / "id"
    out.mkdir()
    (out / "nominal.json").write_text('{"schema": "exo_mj.nominal/1"}')  # an older identification's
    res = _sigterm_when_running([*PY, "identify", "--duration", "600", "--no-rrd", "--out", str(out)],
                                out / "excitation")  # fmt: skip
    assert res.returncode == 143 and "Traceback" not in res.stderr, res.stderr
    assert _status(out / "excitation") == "interrupted"
    assert not (out / "nominal.json").exists()


@pytest.mark.parametrize("command", ["sweep", "table1"])
def test_bad_model_leaves_no_directory_for_sweep_and_table1(tmp_path, capsys, command):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody></mujoco>")
    out = tmp_path / "never"
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.3\n')
    argv = [command, *([str(cfg)] if command == "sweep" else []), "--model", str(bad), "--out", str(out)]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and not out.exists(), err


def test_colliding_geom_with_contacts_disabled_is_a_warning(tmp_path, capsys):
    """The default model disables contacts (all its geoms are visual); a user who makes two geoms
    collidable and keeps the flag gets a warning in result.json, not a silent pass-through."""
    from exo_mj.model import load_model
    from exo_mj.runner import contacts_switched_off_for_colliding_geoms

    assert not contacts_switched_off_for_colliding_geoms(load_model().model)
    collide = 'class="visual" contype="1" conaffinity="1"'
    model = _edited_model(tmp_path, r'<geom name="floor" class="visual"', f'<geom name="floor" {collide}')
    model.write_text(
        model.read_text().replace('<geom name="shank_link" class="visual"', f'<geom name="shank_link" {collide}')
    )
    code = main(["run", "--experiment", "set3", "--duration", "0.2", "--model", str(model), "--no-rrd",
                 "--out", str(tmp_path / "o")])  # fmt: skip
    doc = json.loads((tmp_path / "o" / "result.json").read_text())
    assert code == 0 and any("contacts are disabled" in w for w in doc["warnings"])
