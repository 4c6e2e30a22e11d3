"""Fault injection on sweeps: a torn results.csv row, a full disk (on a run's saved files and on
results.csv), workers after kill -9 of the parent, bounded submission, huge grids, a Dask
cluster without workers, bad scheduler addresses, SIGTERM."""

from __future__ import annotations

import csv
import errno
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import Future
from pathlib import Path

import pytest

import exo_mj.parallel as parallel
import exo_mj.sweep.results as results_mod
from exo_mj.cli import EXIT_WRITE_ERROR, main
from exo_mj.params import ParameterError
from exo_mj.runner import OutputWriteError
from exo_mj.sweep import RESULTS_CSV, parse_sweep, run_sweep

PY = [sys.executable, "-m", "exo_mj.cli"]


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / RESULTS_CSV).open(newline="") as fh:
        return list(csv.DictReader(fh))


def _cfg(n: int, duration_s: float = 0.3, save_runs: bool = False):
    return parse_sweep(
        {
            "sweep": {"experiment": "set3", "duration_s": duration_s, "save_runs": save_runs},
            "grid": {"human_seed": list(range(n))},
        }  # fmt: skip
    )


class InlineExecutor:
    """The Executor protocol, running each job at submit in this process (so that a test can
    monkeypatch what the job calls); records the most jobs ever pending at once."""

    def __init__(self) -> None:
        self.pending: set[Future] = set()
        self.max_pending = 0
        self.cap = 3

    def submit(self, fn, /, *args):
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:
            fut.set_exception(exc)
        self.pending.add(fut)
        self.max_pending = max(self.max_pending, len(self.pending))
        return fut

    def wait_any(self, futures):
        done = [f for f in futures if f.done()]
        self.pending -= set(done)
        return done

    def as_completed(self, futures):
        return iter(list(futures))

    def capacity(self) -> int:
        return self.cap

    def interrupt(self, futures):
        return iter(list(futures))

    def run_fault(self, exc) -> bool:
        return False

    def close(self, *, cancel: bool = False) -> None:
        pass

    def describe(self) -> str:
        return "inline"


# --------------------------------------------------------------------------- torn rows


def test_torn_row_that_ends_in_a_newline_is_redone(tmp_path):
    """The issue's reproduction: cut the last row to a few fields and add a newline."""
    out = tmp_path / "sw"
    cfg = _cfg(3)
    assert run_sweep(cfg, out, executor=InlineExecutor(), log=None).exit_code == 0
    data = (out / RESULTS_CSV).read_bytes()
    lines = data.splitlines(keepends=True)
    torn_id = lines[-1].split(b",")[0].decode()
    (out / RESULTS_CSV).write_bytes(b"".join(lines[:-1]) + b",".join(lines[-1].split(b",")[:10]) + b"\n")
    res = run_sweep(cfg, out, executor=InlineExecutor(), log=None)
    assert res.exit_code == 0 and res.ran == [torn_id]
    rows = _rows(out)
    assert sorted(r["run_id"] for r in rows) == sorted({r["run_id"] for r in rows}) and len(rows) == 3
    assert all(None not in r.values() and r["status"] == "completed" for r in rows)


def test_row_with_an_unparseable_number_is_not_done():
    header = ["run_id", "status", "duration_s", "f_hm_nrms", "wall_time_s"]
    good = dict(zip(header, ["0123456789abcdef", "completed", "0.5", "1.25", "0.1"]))
    assert results_mod.row_is_whole(good, header)
    assert not results_mod.row_is_whole({**good, "f_hm_nrms": "1.2x"}, header)
    assert not results_mod.row_is_whole({**good, "run_id": "0123"}, header)
    assert not results_mod.row_is_whole({**good, "wall_time_s": None}, header)  # missing cell
    assert not results_mod.row_is_whole({**good, None: ["extra"]}, header)  # extra cells


# --------------------------------------------------------------------------- full disk


def test_enospc_on_a_saved_run_stops_the_sweep_and_is_redone(tmp_path, monkeypatch):
    """A run whose files cannot be saved is never a permanent failed row: the sweep stops with
    OutputWriteError, and once space is back the same sweep completes every run."""
    import exo_mj.record as record

    out = tmp_path / "sw"
    cfg = _cfg(3, save_runs=True)
    real = record.write_timeseries_csv
    calls = {"n": 0}

    def second_fails(traj, path):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(traj, path)

    monkeypatch.setattr(record, "write_timeseries_csv", second_fails)
    with pytest.raises(OutputWriteError, match="No space left on device"):
        run_sweep(cfg, out, executor=InlineExecutor(), log=None)
    rows = _rows(out)
    assert len(rows) == 1 and rows[0]["status"] == "completed"
    monkeypatch.setattr(record, "write_timeseries_csv", real)
    res = run_sweep(cfg, out, executor=InlineExecutor(), log=None)
    assert res.exit_code == 0 and len(res.ran) == 2
    assert {r["status"] for r in _rows(out)} == {"completed"} and len(_rows(out)) == 3


def test_enospc_on_results_csv_leaves_whole_rows_and_exit_74(tmp_path, monkeypatch, capsys):
    """A short write then ENOSPC on results.csv: the file is cut back to its last whole row,
    the CLI prints one line and exits 74."""
    out = tmp_path / "sw"
    cfg_file = tmp_path / "s.toml"
    cfg_file.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.3\n[grid]\nhuman_seed = [0, 1, 2]\n')
    real_write = os.write
    state = {"rows": 0}

    def flaky(fd, data):
        if fd == getattr(flaky, "fd", None):
            state["rows"] += 1
            if state["rows"] == 2:
                real_write(fd, data[: len(data) // 2])
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    real_init = results_mod.ResultsFile.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        flaky.fd = self._fd

    monkeypatch.setattr(results_mod.ResultsFile, "__init__", init)
    monkeypatch.setattr(results_mod.os, "write", flaky)
    monkeypatch.setattr("exo_mj.sweep.run.make_executor", lambda workers, scheduler: InlineExecutor())
    code = main(["sweep", str(cfg_file), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_WRITE_ERROR
    assert [ln for ln in err.splitlines() if ln.startswith("exo-mj: error")] and "Traceback" not in err
    assert (out / RESULTS_CSV).read_bytes().endswith(b"\n")
    rows = _rows(out)
    assert len(rows) == 1 and all(results_mod.row_is_whole(r, list(rows[0])) for r in rows)


# --------------------------------------------------------------------------- memory


def test_submission_is_bounded_and_lazy():
    ex = InlineExecutor()
    produced = []

    def jobs():
        for i in range(1000):
            produced.append(i)
            yield i, (i,)

    got = []
    parallel.run_jobs(ex, abs, jobs(), lambda k, v: got.append(v))
    assert sorted(got) == list(range(1000)) and ex.max_pending <= ex.cap


def test_huge_grid_and_huge_samples_are_refused_before_building(tmp_path):
    big = parse_sweep({"sweep": {"experiment": "set3", "duration_s": 0.3},
                       "grid": {"human_seed": list(range(1000)), "noise_seed": list(range(1000)),
                                "low": ["c1", "c2", "c3"]}})  # fmt: skip
    t0 = time.perf_counter()
    with pytest.raises(ParameterError, match="3,000,000 runs.*--allow-large"):
        run_sweep(big, tmp_path / "a", workers=1, log=None)
    rnd = parse_sweep({"sweep": {"experiment": "set3", "duration_s": 0.3, "mode": "random", "samples": 100_000_000},
                       "random": {"payload_kg": {"dist": "uniform", "low": 0.0, "high": 2.0}}})  # fmt: skip
    with pytest.raises(ParameterError, match="--allow-large"):
        run_sweep(rnd, tmp_path / "b", workers=1, log=None)
    assert time.perf_counter() - t0 < 5.0 and not (tmp_path / "a").exists()


def _instant_run(spec, model_path=None, save_dir=None):
    """A stand-in for sweep.worker.run_one: the row of a run, at once, its metric values a
    function of the seed (so that rows differ) and every metric column filled, as a real row."""
    x = 1.0 + spec.human_seed / 7.0
    row = {"run_id": spec.run_id, "status": "completed", "error": "", "wall_time_s": 0.01 * x}
    row.update({col: x * (i + 1) / 3.0 for i, col in enumerate(results_mod.METRIC_COLUMNS.values())})
    return row


def _instant_sweep(monkeypatch, out: Path, n: int, **kw):
    monkeypatch.setattr("exo_mj.sweep.run.run_one", _instant_run)
    monkeypatch.setattr(results_mod.os, "fsync", lambda fd: None)  # thousands of rows: no disk flush
    return run_sweep(_cfg(n), out, executor=InlineExecutor(), log=None, **kw)


def test_sweep_parent_holds_no_row_per_run(tmp_path, monkeypatch):
    """The parent's memory (traced Python allocations, at the peak and with the result in
    hand) grows by well under 200 B per run between a 300- and a 3 000-run sweep; holding each
    results.csv row as a dict of strings cost about 2.8 kB per run at the peak."""
    import tracemalloc

    def traced(n: int) -> tuple[int, int]:
        tracemalloc.start()
        try:
            res = _instant_sweep(monkeypatch, tmp_path / f"sw{n}", n)
            assert res.recorded == n and res.exit_code == 0
            current, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return current, peak

    traced(30)  # first-call caches (imports, the model, json) out of the comparison
    small, big = traced(300), traced(3000)
    per_run_peak = (big[1] - small[1]) / 2700
    per_run_held = (big[0] - small[0]) / 2700
    assert per_run_peak < 200, per_run_peak
    assert per_run_held < 40, per_run_held  # the run ids and ran: 8 B a run each


def test_rows_read_back_in_run_order_last_row_of_an_id(tmp_path, monkeypatch):
    """SweepResult.rows reads this sweep's rows back from results.csv: in the sweep's run
    order (not the file's), the last finished row of an id recorded twice, no other sweep's
    rows; the counts and the summary agree with the file."""
    out = tmp_path / "sw"
    _instant_sweep(monkeypatch, out, 2)  # seeds 0, 1
    lines = (out / RESULTS_CSV).read_bytes().splitlines(keepends=True)
    again = lines[1].replace(b",completed,", b",failed,")  # seed 0 again, now failed: the last row wins
    foreign = b"0123456789abcdef" + lines[2][16:]  # an id of no run of this sweep
    (out / RESULTS_CSV).write_bytes(b"".join([lines[0], lines[2], lines[1], again, foreign]))
    res = _instant_sweep(monkeypatch, out, 4)
    assert res.ran == [r.run_id for r in _cfg(4).runs(res_sha(res))[2:]] and res.skipped == 2
    rows = res.rows
    assert [int(r["human_seed"]) for r in rows] == [0, 1, 2, 3]
    assert rows[0]["status"] == "failed" and rows[1]["status"] == "completed"
    assert res.recorded == 4 and res.failed == 1 and res.exit_code == 1
    assert list(res.iter_rows()) == rows and "4/4 runs" in res.summary()
    (group,) = res.groups
    assert (group["completed"], group["failed"]) == (3, 1)


def res_sha(res) -> str:
    """The model sha256 the sweep's ids hash (read back from its rows)."""
    return next(res.iter_rows())["model_sha256"]


def test_summary_of_an_iterator_equals_the_sorted_list_reference():
    """summarize reads its rows once (an iterator) and gives what sorting each controller's
    values and statistics.median give, exactly; failed runs and non-finite values left out."""
    import math
    import random
    import statistics

    from exo_mj.sweep import summarize

    rnd = random.Random(5)
    rows = [
        {"high": "farc", "low": rnd.choice(["c1", "c3"]), "experiment": "set3",
         "status": rnd.choice(["completed", "completed", "failed"]),
         "f_hm_nrms": rnd.choice([repr(rnd.uniform(0.5, 2.0)), "nan", ""])}
        for _ in range(501)
    ]  # fmt: skip
    got = summarize(iter(rows))
    assert [g["controller"] for g in got] == list(dict.fromkeys(f"farc+{r['low']}" for r in rows))
    for g in got:
        rs = [r for r in rows if f"farc+{r['low']}" == g["controller"]]
        vals = sorted(
            float(r["f_hm_nrms"])
            for r in rs
            if r["status"] == "completed" and r["f_hm_nrms"] and math.isfinite(float(r["f_hm_nrms"]))
        )
        assert (g["min"], g["median"], g["max"]) == (vals[0], statistics.median(vals), vals[-1])
        assert g["completed"] == sum(r["status"] == "completed" for r in rs)
        assert g["failed"] == sum(r["status"] == "failed" for r in rs)


def test_reopening_with_new_columns_streams_the_old_rows_under_them(tmp_path):
    """A results.csv opened for a sweep with more columns is rewritten with them appended:
    every whole row keeps its cells (the new ones empty), a garbled row in the middle is
    dropped and its run no longer counts as done; the ids of finished rows are what remains."""
    path = tmp_path / RESULTS_CSV
    cols = results_mod.result_columns([])
    f = results_mod.ResultsFile(path, cols)
    ids = [f"{i:016x}" for i in range(3)]
    for rid, status in zip(ids, ["completed", "failed", "completed"]):
        f.append({"run_id": rid, "status": status, "experiment": "set3", "duration_s": 0.5, "wall_time_s": 0.1})
    f.close()
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join([lines[0], lines[1], b"0000000000000001,compl,set3\n", lines[3]]))
    f = results_mod.ResultsFile(path, [*cols, "payload_kg"])
    f.close()
    back = _rows(tmp_path)
    assert list(back[0]) == [*cols, "payload_kg"] and [r["run_id"] for r in back] == [ids[0], ids[2]]
    assert all(r["payload_kg"] == "" and r["duration_s"] == "0.5" for r in back)
    assert [results_mod.run_id_str(x) for x in f.finished] == [ids[0], ids[2]]
    assert path.read_bytes().splitlines()[1] == lines[1].rstrip(b"\n") + b","


def test_runs_are_generated_lazily():
    """A grid of a million points yields its first run at once (nothing is built ahead), and
    the list of runs merges what the iterator gives twice."""
    big = parse_sweep({"sweep": {"experiment": "set3", "duration_s": 0.3},
                       "grid": {"human_seed": list(range(1000)), "noise_seed": list(range(1000))}})  # fmt: skip
    t0 = time.perf_counter()
    first = next(big.iter_runs("x"))
    assert time.perf_counter() - t0 < 0.5 and (first.human_seed, first.noise_seed) == (0, 0)
    dup = parse_sweep({"sweep": {"experiment": "set3", "duration_s": 0.3}, "grid": {"human_seed": [3, 1, 3]}})
    assert [r.human_seed for r in dup.iter_runs("x")] == [3, 1, 3]
    assert [r.human_seed for r in dup.runs("x")] == [3, 1]


def test_dask_executor_holds_only_unfinished_futures():
    """Each future a Dask client holds keeps its result on the cluster: after a batch of 40
    jobs the executor holds no more than the batch in flight, not all 40."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as c:
        with distributed.Client(c) as client:
            ex = parallel.DaskExecutor(client)
            got: list[int] = []
            parallel.run_jobs(ex, abs, ((i, (-i,)) for i in range(40)), lambda k, v: got.append(v), max_pending=4)
            assert sorted(got) == list(range(40)) and len(ex._futures) <= 4
            ex.close()


# --------------------------------------------------------------------------- orphans


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc to find the worker processes")
def test_workers_die_within_seconds_of_a_kill_9_of_the_parent(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 600\n[grid]\nhuman_seed = [0, 1, 2, 3]\n')
    proc = subprocess.Popen([*PY, "sweep", str(cfg), "--out", str(tmp_path / "sw"), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(workers := [c for c in _children(proc.pid)]) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)  # 2 workers + the resource tracker
        assert len(workers) >= 2, workers
        time.sleep(1.0)  # the workers are past their initializer, inside a run
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), [w for w in workers if _alive(w)]
    finally:  # if the test fails, leave no orphans behind
        proc.kill()
        for w in workers:
            try:
                os.kill(w, signal.SIGKILL)
            except OSError:
                pass


def test_sigterm_to_the_sweep_parent_stops_like_ctrl_c(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 10.0\n[grid]\nhuman_seed = [0, 1, 2, 3, 4, 5, 6, 7]\n')
    out = tmp_path / "sw"
    argv = [*PY, "sweep", str(cfg), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not (out / RESULTS_CSV).exists() or len(_rows(out)) < 1):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "Traceback" not in err, err
    rows = _rows(out)
    assert 1 <= len(rows) < 8 and all(r["status"] == "completed" for r in rows)
    assert subprocess.run(argv, capture_output=True, timeout=120).returncode == 0
    assert len({r["run_id"] for r in _rows(out)}) == len(_rows(out)) == 8


# --------------------------------------------------------------------------- Dask


@pytest.mark.parametrize("address", ["notanaddress", "tcp://127.0.0.1:1"])
def test_bad_scheduler_address_one_line_fast(tmp_path, capsys, address):
    pytest.importorskip("distributed")
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.3\n')
    t0 = time.perf_counter()
    code = main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--scheduler", address])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert time.perf_counter() - t0 < 8.0


def test_scheduler_file_that_is_not_json(tmp_path, capsys):
    pytest.importorskip("distributed")
    bad = tmp_path / "sched.json"
    bad.write_text("not json")
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\nexperiment = "set3"\nduration_s = 0.3\n')
    code = main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--scheduler", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and "is not JSON" in err and len(err.strip().splitlines()) == 1


def test_dask_cluster_without_workers_stops_with_a_message(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    monkeypatch.setattr(parallel, "NO_WORKERS_TIMEOUT_S", 1.5)
    monkeypatch.setattr(parallel, "DASK_POLL_S", 0.2)
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        t0 = time.perf_counter()
        with pytest.raises(parallel.ClusterError, match="no workers for 1.5 s"):
            run_sweep(_cfg(2), tmp_path / "sw", scheduler=cluster.scheduler_address, log=None)
        assert time.perf_counter() - t0 < 15.0


def test_full_tmpfs_with_save_runs_stops_and_records_no_failed_row(tmp_path):
    """The issue's reproduction on a real 64 KB tmpfs: the saved runs do not fit, the sweep
    stops with one line and exit 74, and no run became a permanent failed row."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    mounted = (
        os.geteuid() == 0
        and subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True
        ).returncode
        == 0
    )
    if not mounted:
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN); ENOSPC is covered by the simulated tests")
    try:
        cfg = tmp_path / "s.toml"
        cfg.write_text(
            '[sweep]\nexperiment = "set3"\nduration_s = 2.0\nsave_runs = true\n[grid]\nhuman_seed = [0, 1]\n'
        )
        res = subprocess.run([*PY, "sweep", str(cfg), "--out", str(mnt / "sw"), "--workers", "1"],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
        assert res.returncode == EXIT_WRITE_ERROR, res.stderr
        assert "Traceback" not in res.stderr
        assert [ln for ln in res.stderr.splitlines() if ln.startswith("exo-mj: error")]
        assert not [r for r in _rows(mnt / "sw") if r["status"] == "failed"]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
