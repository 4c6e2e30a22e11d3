"""In-memory record of one run at the control rate.

The simulation loop appends one row per control tick into a flat float buffer and
preallocated pose arrays (no logging calls inside the loop); writers for CSV, JSON
and Rerun read the finished :class:`Trajectory`.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

import numpy as np

# Ground-truth columns every simulating command writes, in this order, first.
# Units: see COLUMN_UNITS.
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

COLUMN_UNITS: dict[str, str] = {
    "t_s": "s",
    "q_rad": "rad",
    "qdot_rad_s": "rad/s",
    "qh_rad": "rad",
    "f_hm": "N·m (interaction torque about the knee, K·(q_h − q))",
    "p1_pa": "Pa (absolute)",
    "p2_pa": "Pa (absolute)",
    "u": "valve command after saturation, normalised to hyd_valve_limit units",
    "q_ref_rad": "rad (x2d, the low-level reference)",
    "qdot_ref_rad_s": "rad/s (ẋ2d)",
    "xv": "spool position, same units as u",
    "tau_cyl_nm": "N·m (cylinder torque on the knee)",
}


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
    """Row recorder: scalar rows go into one growing ``array('d')`` (``append`` of a list of
    floats costs half of a numpy row assignment), poses into preallocated numpy arrays."""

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
        self.index = {n: i for i, n in enumerate(self.column_names)}
        self._rows = array("d")
        self.body_names = tuple(body_names)
        self.site_names = tuple(site_names)
        self._capacity = capacity
        self._bpos = np.zeros((capacity if body_names else 0, len(body_names), 3))
        self._bquat = np.zeros((capacity if body_names else 0, len(body_names), 4))
        self._spos = np.zeros((capacity if site_names else 0, len(site_names), 3))
        self.n = 0

    @property
    def capacity(self) -> int:
        return self._capacity

    def append(self, values: list[float]) -> None:
        """Add one row: a list with one float per column, in ``column_names`` order."""
        if len(values) != len(self.column_names):
            raise ValueError(f"row of {len(values)} values for {len(self.column_names)} columns")
        if self.n >= self._capacity:
            raise IndexError(f"TrajectoryBuffer is full ({self._capacity} rows)")
        self._rows.fromlist(values)
        self.n += 1

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of the pose slots of the row that the next :meth:`append` adds."""
        return self._bpos[self.n], self._bquat[self.n], self._spos[self.n]

    def trajectory(self) -> Trajectory:
        """A copy of the rows filled so far (works on a partial, interrupted run)."""
        n = self.n
        data = np.frombuffer(self._rows, dtype=np.float64).reshape(n, len(self.column_names))
        cols = {name: data[:, i].copy() for name, i in self.index.items()}
        return Trajectory(
            columns=cols,
            body_names=self.body_names,
            body_pos_m=self._bpos[:n].copy(),
            body_quat=self._bquat[:n].copy(),
            site_names=self.site_names,
            site_pos_m=self._spos[:n].copy(),
        )
