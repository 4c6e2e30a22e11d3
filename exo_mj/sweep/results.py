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
from array import array
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ..files import DirLock as _FileLock
from ..files import DirLockedError, move_into_place, temp_sibling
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


class _Lines:
    """The lines of a binary file, decoded, for csv.reader; ``offset``: the byte offset of the
    next line (csv.reader reads a record's lines only as it needs them)."""

    def __init__(self, fh: BinaryIO) -> None:
        self._fh = fh
        self.offset = fh.tell()

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = self._fh.readline()
        if not line:
            raise StopIteration
        self.offset += len(line)
        return line.decode("utf-8", errors="replace")


def _records(fh: BinaryIO) -> Iterator[tuple[int, list[str] | None]]:
    """(byte offset, cells) of each CSV record of ``fh`` from where it stands; cells is None
    for a record the csv module cannot parse, [] for a blank line."""
    lines = _Lines(fh)
    reader = csv.reader(lines)
    while True:
        start = lines.offset
        try:
            cells = next(reader)
        except StopIteration:
            return
        except csv.Error:
            cells = None
        yield start, cells


def _as_row(header: Sequence[str], cells: list[str]) -> dict[str | None, Any]:
    """A record as csv.DictReader makes it: missing cells None, extra cells a list under None."""
    row: dict[str | None, Any] = dict(zip(header, cells))
    if len(cells) > len(header):
        row[None] = cells[len(header) :]
    else:
        for c in header[len(cells) :]:
            row[c] = None
    return row


def _read_header(fh: BinaryIO) -> list[str]:
    first = next(_records(fh), (0, None))[1]
    return list(first or [])


def _body(fh: BinaryIO, header: Sequence[str]) -> Iterator[tuple[int, dict[str, str] | None]]:
    """(offset, row) of every record after the header: the row if whole, None if not (a torn
    or garbled line); blank lines and rows of empty cells are skipped, as no rows."""
    for offset, cells in _records(fh):
        if cells is None:
            yield offset, None
            continue
        if not cells:
            continue
        row = _as_row(header, cells)
        if row_is_whole(row, header):
            yield offset, row  # type: ignore[misc]
        elif any(v for k, v in row.items() if k is not None):
            yield offset, None


def run_id_int(rid: str) -> int:
    """A run id (16 hex digits) as the unsigned 64-bit integer it spells."""
    return int(rid, 16)


def run_id_str(n: int) -> str:
    """The run id spelled by the unsigned 64-bit integer ``n`` (inverse of :func:`run_id_int`)."""
    return f"{int(n):016x}"


def sweep_rows(path: Path, run_ids: np.ndarray) -> Iterator[dict[str, str]]:
    """The finished rows of results.csv whose id is in ``run_ids`` (uint64, no repeats), in
    the order of ``run_ids``, the last of an id's rows if it has several: the file is read
    twice (the byte offset of each id's row, 8 B per id, then each row read at its offset),
    never held."""
    order = np.argsort(run_ids, kind="stable")
    ids = run_ids[order]
    offsets = np.full(len(ids), -1, dtype=np.int64)
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise OutputError(f"cannot read {path}: {exc.strerror or exc}") from None
    with fh:
        header = _read_header(fh)
        for offset, row in _body(fh, header):
            if row is None or row["status"] not in FINISHED:
                continue
            x = np.uint64(run_id_int(row["run_id"]))
            k = int(np.searchsorted(ids, x))
            if k < len(ids) and ids[k] == x:
                offsets[order[k]] = offset
        for offset in offsets:
            if offset >= 0:
                fh.seek(int(offset))
                row = next(_body(fh, header))[1]
                assert row is not None  # whole when it was read above
                yield row


class ResultsFile:
    """``DIR/results.csv``, append-only: each row is one ``os.write`` then ``fsync``.

    Opening an existing file truncates a torn last line (a write cut by a crash) and, if the
    sweep has new columns or the file has rows that are not whole, rewrites it atomically
    (streamed through a temporary file) with the new columns appended to the header.  No row
    is kept in memory: :attr:`finished` holds the ids of the finished rows found on opening
    (8 B a row), and rows are read back with :func:`sweep_rows`.
    """

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        self._dropped = 0  #: rows of the file that were not whole (dropped; their runs are redone)
        header, self.finished = self._scan(path)
        if header is None:
            self.columns = list(columns)
            self._rewrite(None)
        else:
            if "run_id" not in header or "status" not in header:
                raise OutputError(f"{path} exists but is not an exo-mj sweep results file (no run_id/status columns)")
            self.columns = header + [c for c in columns if c not in header]
            if self.columns != header or self._dropped:
                self._rewrite(header)
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        except OSError as exc:
            raise OutputError(f"cannot open {path}: {exc.strerror or exc}") from None

    def _scan(self, path: Path) -> tuple[list[str] | None, np.ndarray]:
        """The header (None: no file, or only blanks) and the sorted ids (uint64) of the
        finished rows; a torn last line (no newline) is cut off the file first."""
        none = np.zeros(0, dtype=np.uint64)
        try:
            with path.open("rb") as fh:
                if _blank(fh):
                    return None, none
                size = fh.seek(0, os.SEEK_END)
                keep = _last_line_end(fh, size)
                if keep != size:  # torn last row: drop it, the run is redone
                    with path.open("r+b") as wh:
                        wh.truncate(keep)
                        os.fsync(wh.fileno())
                    if keep == 0:
                        return None, none
            with path.open("rb") as fh:  # afresh: the buffer of the first may hold the cut line
                header = _read_header(fh)
                ids = array("Q")
                for _offset, row in _body(fh, header):
                    if row is None:
                        self._dropped += 1
                    elif row["status"] in FINISHED:
                        ids.append(run_id_int(row["run_id"]))
        except FileNotFoundError:
            return None, none
        except OSError as exc:
            raise OutputError(f"cannot read {path}: {exc.strerror or exc}") from None
        return header, np.unique(np.frombuffer(ids, dtype=np.uint64))

    def _line(self, row: Mapping[str | None, Any]) -> bytes:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([_cell(row.get(c)) for c in self.columns])
        return buf.getvalue().encode("utf-8")

    def _rewrite(self, header: list[str] | None) -> None:
        """Replace the file by the header of :attr:`columns` and, with ``header`` (the file's
        own), every whole row of the file under the new columns; atomic, streamed."""
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(self.columns)
        try:
            tmp = temp_sibling(self.path)
            try:
                with tmp.open("wb") as out:
                    out.write(buf.getvalue().encode())
                    if header is not None:
                        with self.path.open("rb") as fh:
                            _read_header(fh)
                            for _offset, row in _body(fh, header):
                                if row is not None:
                                    out.write(self._line(row))
                    out.flush()
                    os.fsync(out.fileno())
                move_into_place(tmp, self.path)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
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

    def close(self) -> None:
        os.close(self._fd)


def _blank(fh: BinaryIO) -> bool:
    """True if the file holds nothing but whitespace (read in blocks until a non-blank one)."""
    fh.seek(0)
    while block := fh.read(1 << 16):
        if block.strip():
            return False
    return True


def _last_line_end(fh: BinaryIO, size: int) -> int:
    """The offset just after the file's last newline (0 if none), read backwards in blocks."""
    end = size
    while end > 0:
        start = max(0, end - (1 << 16))
        fh.seek(start)
        i = fh.read(end - start).rfind(b"\n")
        if i >= 0:
            return start + i + 1
        end = start
    return 0


class DirLock(_FileLock):
    """exo_mj.files.DirLock with the sweep's message: two commands may not write to one DIR."""

    def __enter__(self) -> DirLock:
        try:
            super().__enter__()
        except DirLockedError as exc:
            raise OutputError(str(exc)) from None
        return self
