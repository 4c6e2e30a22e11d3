"""Parameter sweeps: many independent closed-loop runs, one row each in ``DIR/results.csv``.

A sweep is described by a TOML file (format: examples/README.md) and expands into runs,
each a :class:`RunSpec` (experiment, duration, controller, seeds, plant edits, controller
gains).  A run's id is a hash of its parameters, so the same command run again finds what
is already in ``results.csv`` and runs only the rest.

Data flow: TOML → :class:`SweepConfig` (:mod:`.config`; names and types in :mod:`.names`)
→ a :class:`RunSpec` per run, built as it is submitted (:meth:`SweepConfig.iter_runs`) →
an executor of :mod:`exo_mj.parallel` (``LocalExecutor``, or ``DaskExecutor`` passed as
``run_sweep(..., executor=...)``) → :func:`run_one` in a worker (:mod:`.worker`) → one CSV
row, appended, flushed and fsync'ed in the parent as each run finishes, and not kept: the
parent holds no row (:mod:`.results`, orchestrated by :mod:`.run`).
Nothing that finished is lost to a crash, a killed worker or Ctrl-C; a run that raises or
diverges is recorded as ``failed`` with its error.
"""

from .config import RunSpec, SweepConfig, load_sweep, parse_sweep, run_id
from .results import METRIC_COLUMNS, RESULTS_CSV
from .run import SweepResult, render_summary, run_sweep, summarize
from .worker import run_one, simulate_run

__all__ = [
    "METRIC_COLUMNS",
    "RESULTS_CSV",
    "RunSpec",
    "SweepConfig",
    "SweepResult",
    "load_sweep",
    "parse_sweep",
    "render_summary",
    "run_id",
    "run_one",
    "run_sweep",
    "simulate_run",
    "summarize",
]
