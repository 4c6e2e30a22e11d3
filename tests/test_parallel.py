"""exo_mj.parallel: the one executor layer and its Ctrl-C policy, on tiny jobs (no simulation).

The jobs live in this module so that spawned workers can import them.  Timing bounds are
generous (the machine is shared): they only tell "stopped within a second or two" apart
from "ran the 30 s job to its end".
"""

from __future__ import annotations

import time

import pytest

import exo_mj.parallel as parallel
import exo_mj.sweep.run
import exo_mj.table1
from exo_mj.parallel import LocalExecutor, run_jobs
from exo_mj.params import ParameterError

LONG_S = 30.0


def _sleep_job(key: int, duration_s: float) -> tuple[str, int]:
    """A job that, like a simulation, returns what it has when interrupted."""
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < duration_s:
            time.sleep(0.005)
    except KeyboardInterrupt:
        return "interrupted", key
    return "done", key


def _failing_job(key: int) -> int:
    if key == 1:
        raise ValueError(f"bad job {key}")
    return key * 10


def test_results_and_errors_reach_the_callbacks():
    results, errors = {}, {}
    with LocalExecutor(2) as ex:
        run_jobs(
            ex,
            _failing_job,
            [(k, (k,)) for k in range(4)],
            lambda k, v: results.__setitem__(k, v),
            lambda k, e: errors.__setitem__(k, str(e)),
        )
    assert results == {0: 0, 2: 20, 3: 30} and errors == {1: "bad job 1"}
    with LocalExecutor(1) as ex, pytest.raises(ValueError, match="bad job 1"):  # no on_error: it propagates
        run_jobs(ex, _failing_job, [(1, (1,))], lambda k, v: None)


def test_ctrl_c_stops_running_jobs_collects_their_results_and_reraises():
    """Ctrl-C in the parent after the first result (the KeyboardInterrupt that Python's SIGINT
    handler raises, raised here in the callback itself so that the test does not depend on
    which thread the OS hands a self-sent signal to; the signal path end to end is tested with
    real processes in test_reliability.py and test_sweep.py): the running job returns its
    partial result, which reaches on_result; queued jobs never run; KeyboardInterrupt is
    raised again, within seconds rather than LONG_S."""
    got: dict[int, tuple[str, int]] = {}

    def on_result(key: int, value: tuple[str, int]) -> None:
        got[key] = value
        if key == 0:
            raise KeyboardInterrupt

    jobs = [(0, (0, 0.3))] + [(k, (k, LONG_S)) for k in range(1, 6)]
    t0 = time.monotonic()
    with LocalExecutor(2) as ex:
        for fut in [ex.submit(_sleep_job, -1, 0.0) for _ in range(2)]:  # start both workers first
            fut.result()
        with pytest.raises(KeyboardInterrupt):
            run_jobs(ex, _sleep_job, jobs, on_result)
    assert time.monotonic() - t0 < LONG_S / 2
    assert got[0] == ("done", 0) and got[1] == ("interrupted", 1)
    assert all(v[0] == "interrupted" for k, v in got.items() if k != 0)  # nothing else ran to its end


def test_workers_must_be_a_positive_whole_number():
    with pytest.raises(ParameterError, match="workers = 0 must be a whole number >= 1"):
        LocalExecutor(0)
    with pytest.raises(ParameterError, match="with --scheduler the Dask cluster has the workers"):
        parallel.make_executor(workers=2, scheduler="tcp://127.0.0.1:1")


def test_commands_run_their_jobs_through_parallel():
    """table1, the sweep and the figure script share run_jobs (and so the Ctrl-C policy)."""
    import importlib.util
    from pathlib import Path

    assert exo_mj.table1.run_jobs is parallel.run_jobs
    assert exo_mj.sweep.run.run_jobs is parallel.run_jobs
    path = Path(__file__).resolve().parents[1] / "scripts" / "paper_figures.py"
    spec = importlib.util.spec_from_file_location("paper_figures", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.run_jobs is parallel.run_jobs and mod.LocalExecutor is parallel.LocalExecutor
