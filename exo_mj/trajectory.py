"""In-memory record of one run at the control rate.

The simulation loop hands the recorder named records once per control tick: the plant's
ground truth, the measurement and the controller's diagnostics.  The columns follow from
the records' field names, so a new plant signal is one more field of the ground-truth
record.  Rows go into a flat float buffer, poses into preallocated arrays (no logging calls
inside the loop); writers for CSV, JSON and Rerun read the finished :class:`Trajectory`.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

import numpy as np

from .measurement import Measurement

# Ground-truth columns every simulating command writes, in this order, first (the CSV writer's
# order; the rest follow sorted).  Units: exo_mj.plant.PlantTruth, Measurement and the controller.
CORE_COLUMNS: tuple[str, ...] = (
    "t_s",
    "q_rad",
    "qdot_rad_s",
    "qh_rad",
    "f_hm",
    "p1_pa",
    "p2_pa",
    "u",
    "q_ref_rad",
)

#: Columns derived after the run as copies of controller diagnostics (NaN when the controller
#: has no such diagnostic): the motion reference x2d, ẋ2d of the cascade.
REFERENCE_ALIASES: dict[str, str] = {"q_ref_rad": "ctrl_x2d", "qdot_ref_rad_s": "ctrl_x2d_dot"}

if Measurement._fields[0] != "t_s":  # record() drops the measurement's time stamp by position
    raise ImportError("Measurement must start with t_s")


@dataclass
class Trajectory:
    """Time series of one run, sampled at the control instants.

    Attributes:
        columns: name → 1-D float64 array of length ``n``; ``"t_s"`` always present.
            Ground truth uses the CORE_COLUMNS names; measurement columns start with
            ``meas_``; controller diagnostics start with ``ctrl_``.
        body_names: bodies whose world pose is recorded for the 3D view.
        body_pos_m: (n, nbody, 3) world positions [m].
        body_quat: (n, nbody, 4) world orientations, MuJoCo (w, x, y, z) order.
        site_names: sites whose world position is recorded (cylinder ends).
        site_pos_m: (n, nsite, 3) world positions [m].
    """

    columns: dict[str, np.ndarray]
    body_names: tuple[str, ...] = ()
    body_pos_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    body_quat: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 4)))
    site_names: tuple[str, ...] = ()
    site_pos_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))

    @property
    def n(self) -> int:
        return int(self.columns["t_s"].shape[0])

    @property
    def t_s(self) -> np.ndarray:
        return self.columns["t_s"]

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"no column {name!r}; columns are {sorted(self.columns)}") from None


class TrajectoryBuffer:
    """Row recorder: scalar rows go into one growing ``array('d')`` (extending it from a list
    of floats is cheaper than assigning a numpy row), poses into preallocated numpy arrays.
    Filling it past ``capacity`` rows raises IndexError.

    :meth:`for_run` makes the recorder of the simulation loop, which takes named records
    (:meth:`record`); the plain constructor takes rows of floats (:meth:`append`).
    """

    def __init__(
        self,
        column_names: tuple[str, ...],
        capacity: int,
        body_names: tuple[str, ...] = (),
        site_names: tuple[str, ...] = (),
    ) -> None:
        if len(set(column_names)) != len(column_names):
            raise ValueError(f"duplicate column names in {column_names}")
        self.column_names = tuple(column_names)
        self._width = len(self.column_names)
        self._rows = array("d")
        self.body_names = tuple(body_names)
        self.site_names = tuple(site_names)
        self._capacity = capacity
        self._bpos = np.zeros((capacity if body_names else 0, len(body_names), 3))
        self._bquat = np.zeros((capacity if body_names else 0, len(body_names), 4))
        self._spos = np.zeros((capacity if site_names else 0, len(site_names), 3))
        self._diagnostic_names: tuple[str, ...] = ()
        self._aliases: dict[str, str] = {}
        self.n = 0

    @classmethod
    def for_run(
        cls,
        truth_fields: tuple[str, ...],
        diagnostic_names: tuple[str, ...],
        capacity: int,
        body_names: tuple[str, ...] = (),
        site_names: tuple[str, ...] = (),
    ) -> TrajectoryBuffer:
        """The recorder of one simulation.  Its columns, in row order: the ground-truth
        record's field names, ``meas_<field>`` for the measurement's fields but t_s, and
        ``ctrl_<name>`` for the controller's ``diagnostic_names``; the finished trajectory
        also has the :data:`REFERENCE_ALIASES` columns."""
        diagnostic_names = tuple(diagnostic_names)
        columns = (
            *truth_fields,
            *(f"meas_{f}" for f in Measurement._fields[1:]),  # t_s equals the truth's
            *(f"ctrl_{n}" for n in diagnostic_names),
        )
        clash = set(REFERENCE_ALIASES) & set(columns)
        if clash:
            raise ValueError(f"columns {sorted(clash)} are derived from controller diagnostics; rename them")
        buf = cls(columns, capacity, body_names, site_names)
        buf._diagnostic_names = diagnostic_names
        buf._aliases = REFERENCE_ALIASES
        return buf

    def append(self, values: list[float]) -> None:
        """Add one row: a list with one float per column, in ``column_names`` order."""
        if len(values) != len(self.column_names):
            raise ValueError(f"row of {len(values)} values for {len(self.column_names)} columns")
        if self.n >= self._capacity:
            raise IndexError(f"TrajectoryBuffer is full ({self._capacity} rows)")
        self._rows.fromlist(values)
        self.n += 1

    def record(self, truth: tuple[float, ...], meas: Measurement, diagnostics: dict[str, float]) -> None:
        """Add one sample of a :meth:`for_run` recorder: the ground-truth record, the
        measurement and the controller's diagnostics (read under its ``diagnostic_names``)."""
        row = [*truth, *meas[1:], *map(diagnostics.__getitem__, self._diagnostic_names)]
        if len(row) != self._width:  # append's checks, inline: this runs every sample
            raise ValueError(f"row of {len(row)} values for {self._width} columns {self.column_names}")
        if self.n >= self._capacity:
            raise IndexError(f"TrajectoryBuffer is full ({self._capacity} rows)")
        self._rows.fromlist(row)
        self.n += 1

    def extend(self, rows: np.ndarray) -> None:
        """Add the rows of a C-contiguous float64 array of shape (m, len(column_names))."""
        rows = np.ascontiguousarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != self._width:
            raise ValueError(f"rows of shape {rows.shape} for {self._width} columns")
        if self.n + rows.shape[0] > self._capacity:
            raise IndexError(f"TrajectoryBuffer is full ({self._capacity} rows)")
        self._rows.frombytes(rows.tobytes())
        self.n += rows.shape[0]

    def pose_slots(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of the pose slots of row ``i`` (for a loop that adds its rows in one :meth:`extend`)."""
        return self._bpos[i], self._bquat[i], self._spos[i]

    def pose_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The whole pose buffers (rows × bodies × 3, × 4, rows × sites × 3), for compiled code."""
        return self._bpos, self._bquat, self._spos

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of the pose slots of the row that the next :meth:`append` or :meth:`record` adds."""
        return self._bpos[self.n], self._bquat[self.n], self._spos[self.n]

    def trajectory(self) -> Trajectory:
        """A copy of the rows filled so far (works on a partial, interrupted run)."""
        n, width = self.n, len(self.column_names)
        # Only the first n rows: a stop signal that lands between a row's fromlist and n += 1
        # leaves one more row's values in the buffer, which are not a recorded sample.
        data = np.frombuffer(self._rows, dtype=np.float64)[: n * width].reshape(n, width)
        cols = {name: data[:, i].copy() for i, name in enumerate(self.column_names)}
        for alias, source in self._aliases.items():
            cols[alias] = cols[source].copy() if source in cols else np.full(n, np.nan)
        return Trajectory(
            columns=cols,
            body_names=self.body_names,
            body_pos_m=self._bpos[:n].copy(),
            body_quat=self._bquat[:n].copy(),
            site_names=self.site_names,
            site_pos_m=self._spos[:n].copy(),
        )
