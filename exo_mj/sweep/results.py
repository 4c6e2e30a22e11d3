"""``DIR/results.csv``, a sweep's one output: one row per finished run, appended as it finishes.

Each row is written with one ``os.write`` and fsync'ed, so a crash leaves at most a torn
last line.  On open a row counts only if it is whole: every column of the header present,
no extra cells, a 16-hex-digit run id, and every numeric cell a number (or empty); any other
row is dropped from the file (the run is redone).  An exclusive lock on ``DIR/.exo_mj.lock``
(exo_mj.files.DirLock) keeps two commands from writing to the same directory.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..files import DirLock as _FileLock
from ..files import DirLockedError, atomic_write_bytes
from ..runner import OutputError, OutputWriteError
from .names import RUN_PARAMS

RESULTS_CSV = "results.csv"
FINISHED = ("completed", "failed")  #: statuses that count as done on resume
#: A worker's status for a run whose saved files could not be written: never a row.
OUTPUT_ERROR = "output_error"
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


#: Cells that must parse as a float (or be empty) in a whole row.
NUMERIC_COLUMNS = ("duration_s", *METRIC_COLUMNS.values(), "wall_time_s")


def row_is_whole(row: Mapping[str | None, str | None], header: Sequence[str]) -> bool:
    """True if a csv.DictReader row of results.csv is a complete, parseable row (module docstring)."""
    if None in row or any(row.get(c) is None for c in header):  # extra cells / missing cells
        return False
    rid = row.get("run_id") or ""
    if len(rid) != 16 or any(ch not in "0123456789abcdef" for ch in rid) or not row.get("status"):
        return False
    for c in NUMERIC_COLUMNS:
        v = row.get(c)
        if v:
            try:
                float(v)
            except ValueError:
                return False
    return True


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
        self._dropped = 0  #: rows of the file that were not whole (dropped; their runs are redone)
        header, self.rows = self._read(path)
        if header is None:
            self.columns = list(columns)
            self._rewrite([])
        else:
            if "run_id" not in header or "status" not in header:
                raise OutputError(f"{path} exists but is not an exo-mj sweep results file (no run_id/status columns)")
            self.columns = header + [c for c in columns if c not in header]
            if self.columns != header or self._dropped:
                self._rewrite(self.rows)
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        except OSError as exc:
            raise OutputError(f"cannot open {path}: {exc.strerror or exc}") from None

    def _read(self, path: Path) -> tuple[list[str] | None, list[dict[str, str]]]:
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
        reader = csv.DictReader(io.StringIO(data.decode("utf-8", errors="replace"), newline=""))
        header = list(reader.fieldnames or [])
        rows = []
        for r in reader:
            if row_is_whole(r, header):
                rows.append(r)
            elif any(v for k, v in r.items() if k is not None):  # blank lines are no rows
                self._dropped += 1
        return header, rows

    def _line(self, row: Mapping[str, Any]) -> bytes:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([_cell(row.get(c)) for c in self.columns])
        return buf.getvalue().encode("utf-8")

    def _rewrite(self, rows: list[Mapping[str, Any]]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(self.columns)
        try:
            atomic_write_bytes(self.path, buf.getvalue().encode() + b"".join(self._line(r) for r in rows))
        except OSError as exc:
            raise OutputError(f"cannot write {self.path}: {exc.strerror or exc}") from None

    def append(self, row: Mapping[str, Any]) -> None:
        """Append one row (one write, then fsync).  An OS error (a full disk) truncates the file
        back to its last whole row and raises OutputWriteError: the run is redone on resume."""
        line = self._line(row)
        size = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            n = os.write(self._fd, line)  # one write: a row is in the file whole or not at all
            if n != len(line):
                raise OSError(28, "short write (No space left on device?)")
            os.fsync(self._fd)
        except OSError as exc:
            try:
                os.ftruncate(self._fd, size)
            except OSError:
                pass  # the next open drops the torn row
            raise OutputWriteError(f"cannot append to {self.path}: {exc.strerror or exc}") from None
        self.rows.append({c: _cell(row.get(c)) for c in self.columns})

    def close(self) -> None:
        os.close(self._fd)


class DirLock(_FileLock):
    """exo_mj.files.DirLock with the sweep's message: two commands may not write to one DIR."""

    def __enter__(self) -> DirLock:
        try:
            super().__enter__()
        except DirLockedError as exc:
            raise OutputError(str(exc)) from None
        return self
