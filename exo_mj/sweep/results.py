"""``DIR/results.csv``, a sweep's one output: one row per finished run, appended as it finishes.

Each row is written with one ``os.write`` and fsync'ed, so a crash leaves at most a torn
last line, which the next open drops (the run is redone).  An exclusive lock on
``DIR/.sweep.lock`` keeps two sweeps from appending to the same file.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..files import atomic_write_bytes
from ..runner import OutputError
from .names import RUN_PARAMS

RESULTS_CSV = "results.csv"
FINISHED = ("completed", "failed")  #: statuses that count as done on resume
#: Keys of exo_mj.metrics.run_metrics → results.csv column ("duration_s" is taken by the config).
METRIC_COLUMNS: dict[str, str] = {
    "f_hm_nrms": "f_hm_nrms",
    "f_hm_nrms_human": "f_hm_nrms_human",
    "f_hm_nrms_from_1s": "f_hm_nrms_from_1s",
    "qdot_err_rms": "qdot_err_rms",
    "f_hm_rms": "f_hm_rms",
    "qdot_rms": "qdot_rms",
    "f_hm_max_abs": "f_hm_max_abs",
    "track_err_rms_rad": "track_err_rms_rad",
    "track_err_max_rad": "track_err_max_rad",
    "valve_saturated_fraction": "valve_saturated_fraction",
    "cavitation_fraction": "cavitation_fraction",
    "end_stop_fraction": "end_stop_fraction",
    "duration_s": "simulated_s",
    "final_theta_hat_1": "final_theta_hat_1",
    "final_theta_hat_2": "final_theta_hat_2",
    "final_theta_hat_e": "final_theta_hat_e",
}


def result_columns(extra_names: Sequence[str]) -> list[str]:
    """The columns of a sweep's results.csv; ``extra_names``: the plant and controller names it sets."""
    return [
        "run_id",
        "status",
        "experiment",
        "duration_s",
        *RUN_PARAMS,
        *extra_names,
        "nominal",
        "nominal_source",
        "model_sha256",
        *METRIC_COLUMNS.values(),
        "wall_time_s",
        "error",
    ]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # round-trips exactly
    return str(v)


class ResultsFile:
    """``DIR/results.csv``, append-only: each row is one ``os.write`` then ``fsync``.

    Opening an existing file truncates a torn last line (a write cut by a crash) and, if the
    sweep has new columns, rewrites the file atomically with them appended to the header.
    """

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        header, self.rows = self._read(path)
        if header is None:
            self.columns = list(columns)
            self._rewrite([])
        else:
            if "run_id" not in header or "status" not in header:
                raise OutputError(f"{path} exists but is not an exo-mj sweep results file (no run_id/status columns)")
            self.columns = header + [c for c in columns if c not in header]
            if self.columns != header:
                self._rewrite(self.rows)
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    @staticmethod
    def _read(path: Path) -> tuple[list[str] | None, list[dict[str, str]]]:
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None, []
        except OSError as exc:
            raise OutputError(f"cannot read {path}: {exc.strerror or exc}") from None
        if not data.strip():
            return None, []
        if not data.endswith(b"\n"):  # torn last row: drop it, the run is redone
            keep = data.rfind(b"\n") + 1
            with path.open("r+b") as fh:
                fh.truncate(keep)
                os.fsync(fh.fileno())
            data = data[:keep]
            if not data:
                return None, []
        reader = csv.DictReader(io.StringIO(data.decode("utf-8"), newline=""))
        rows = [r for r in reader if r.get("run_id") and r.get("status")]
        return list(reader.fieldnames or []), rows

    def _line(self, row: Mapping[str, Any]) -> bytes:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([_cell(row.get(c)) for c in self.columns])
        return buf.getvalue().encode("utf-8")

    def _rewrite(self, rows: list[Mapping[str, Any]]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(self.columns)
        atomic_write_bytes(self.path, buf.getvalue().encode() + b"".join(self._line(r) for r in rows))

    def append(self, row: Mapping[str, Any]) -> None:
        line = self._line(row)
        os.write(self._fd, line)  # one write: a row is in the file whole or not at all
        os.fsync(self._fd)
        self.rows.append({c: _cell(row.get(c)) for c in self.columns})

    def close(self) -> None:
        os.close(self._fd)


class DirLock:
    """An exclusive flock on DIR/.sweep.lock: two sweeps may not append to one results.csv."""

    def __init__(self, out: Path) -> None:
        self.path = out / ".sweep.lock"
        self._fh = None

    def __enter__(self) -> DirLock:
        self._fh = self.path.open("w")
        try:
            import fcntl

            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except OSError:
            self._fh.close()
            raise OutputError(f"another exo-mj sweep is writing to {self.path.parent} (lock {self.path})") from None
        return self

    def __exit__(self, *exc) -> None:
        self._fh.close()
