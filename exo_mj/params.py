"""Frozen, range-checked parameter records of the plant.

All values are SI. Each record validates itself when created and names the
offending field, its value and its valid range in the error, so a bad MJCF or
a bad sweep value stops with a message a user can act on.

The *values* live in ``models/knee_exo.xml`` (``<custom><numeric>``), where
each one carries its source; this module only defines names, units and ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any


class ParameterError(ValueError):
    """A parameter is missing, malformed or outside its physical range."""


#: Longest run the simulator accepts [s].
MAX_DURATION_S = 3600.0

#: Heaviest payload accepted [kg]: an order of magnitude above what the default cylinder can
#: hold at the shank, so any rig a user models fits, while a typo (1e300) is refused before
#: MuJoCo turns it into NaN.
MAX_PAYLOAD_KG = 200.0

#: Coarsest MuJoCo timestep the plant's accuracy tests cover [s] (tests/test_plant.py holds the
#: plant within 0.3 % of Ps of a Radau solution of Eq. 1 at the default 1 ms); a model with a
#: coarser <option timestep> runs, with a warning in result.json.
TESTED_TIMESTEP_MAX_S = 1e-3


def chamber_volumes(
    q_rad: float, moment_arm_m: float, area_1_m2: float, area_2_m2: float, volume_1_m3: float, volume_2_m3: float
) -> tuple[float, float]:
    """V1 = Vh1 − A1·h·q, V2 = Vh2 + A2·h·q [m³] (paper Eq. 1 with the erratum of docs/notes.md §1).

    The one formula of the chamber volumes, for the plant (:class:`HydraulicParams`, the
    hydraulic kernels) and for the controller's nominal model alike.  Plain Python on floats,
    so that numba compiles the same function; s = h·q is formed first, then each volume.
    """
    s = moment_arm_m * q_rad
    return volume_1_m3 - area_1_m2 * s, volume_2_m3 + area_2_m2 * s


def no_load_velocity_gain(
    moment_arm_m: float,
    area_1_m2: float,
    area_2_m2: float,
    flow_gain_1: float,
    flow_gain_2: float,
    supply_pressure_pa: float,
    return_pressure_pa: float,
) -> float:
    """The valve's no-load knee speed per unit command |q̇|/u [rad/s] (what C1's VF inverts).

    With u > 0 chamber 1 is fed from supply and chamber 2 drains to tank (q̇ < 0).  At no load
    the cylinder exerts no torque, A1·P1 = A2·P2, and both lands pass the piston's flow:
    kq1·√(Ps − P1)/A1 = kq2·√(P2 − Pr)/A2 = h·|q̇|.  Squared, this is linear in P1:
    P1 = (kq1²·Ps/A1² + kq2²·Pr/A2²) / (kq1²/A1² + kq2²·A1/A2³).  Holds for matched and
    symmetric spools alike.  The one formula, for the plant's figures (exo_mj.rig) and the
    controller's nominal model alike.
    """
    c1 = flow_gain_1 * flow_gain_1 / (area_1_m2 * area_1_m2)
    c2 = flow_gain_2 * flow_gain_2 / (area_2_m2 * area_2_m2)
    p1 = (c1 * supply_pressure_pa + c2 * return_pressure_pa) / (c1 + c2 * area_1_m2 / area_2_m2)
    return flow_gain_1 * math.sqrt(supply_pressure_pa - p1) / (area_1_m2 * moment_arm_m)


@dataclass(frozen=True)
class Range:
    """Closed or half-open admissible interval of a parameter."""

    lo: float
    hi: float = math.inf
    lo_open: bool = False

    def contains(self, x: float) -> bool:
        if not math.isfinite(x):
            return False
        if self.lo_open:
            return self.lo < x <= self.hi
        return self.lo <= x <= self.hi

    def describe(self) -> str:
        """The interval in mathematical notation; an unbounded side is open (inf is not a value)."""
        left = "(" if self.lo_open else "["
        right = ")" if self.hi == math.inf else "]"
        return f"{left}{self.lo:g}, {self.hi:g}{right}"


def _check(record: Any, ranges: dict[str, Range]) -> None:
    for f in fields(record):
        rng = ranges.get(f.name)
        if rng is None:
            continue
        value = getattr(record, f.name)
        if not rng.contains(float(value)):
            raise ParameterError(
                f"{type(record).__name__}.{f.name} = {value!r} is out of range; valid range is {rng.describe()}"
            )


# Names of the MJCF <numeric> elements that make up HydraulicParams, mapped to
# the dataclass field.  Single source of truth for the MJCF <-> Python link.
HYD_NUMERIC_FIELDS: dict[str, str] = {
    "hyd_supply_pressure_pa": "supply_pressure_pa",
    "hyd_return_pressure_pa": "return_pressure_pa",
    "hyd_area_1_m2": "area_1_m2",
    "hyd_area_2_m2": "area_2_m2",
    "hyd_volume_1_m3": "volume_1_m3",
    "hyd_volume_2_m3": "volume_2_m3",
    "hyd_bulk_modulus_pa": "bulk_modulus_pa",
    "hyd_moment_arm_m": "moment_arm_m",
    "hyd_flow_gain_1": "flow_gain_1",
    "hyd_flow_gain_2": "flow_gain_2",
    "hyd_leakage_m3_s_pa": "leakage_m3_s_pa",
    "hyd_laminar_dp_pa": "laminar_dp_pa",
    "hyd_spool_bandwidth_rad_s": "spool_bandwidth_rad_s",
    "hyd_valve_limit": "valve_limit",
    "hyd_cavitation_pa": "cavitation_pa",
    "hyd_max_pressure_pa": "max_pressure_pa",
    "knee_coulomb_nm": "coulomb_nm",
    "knee_coulomb_slope_s_rad": "coulomb_slope_s_rad",
    "hyd_null_leakage_m3_s_pa": "null_leakage_m3_s_pa",
}


@dataclass(frozen=True)
class HydraulicParams:
    """Valve-controlled single-rod cylinder acting on the knee (paper Eq. 1).

    Sign convention (paper Eq. 1, docs/notes.md §1): q̇ > 0 compresses chamber 1, so
    ``V1 = Vh1 − A1·h·q`` and ``V2 = Vh2 + A2·h·q``; the cylinder torque on
    the knee is ``τ = −h·(P1·A1 − P2·A2)``; u > 0 connects chamber 1 to supply
    and chamber 2 to return.
    """

    supply_pressure_pa: float  #: Ps, absolute supply pressure [Pa]
    return_pressure_pa: float  #: Pr, absolute tank pressure [Pa]
    area_1_m2: float  #: A1, piston (cap-side) area [m²]
    area_2_m2: float  #: A2, annulus (rod-side) area [m²]
    volume_1_m3: float  #: Vh1, chamber-1 volume incl. hoses at q = 0 [m³]
    volume_2_m3: float  #: Vh2, chamber-2 volume incl. hoses at q = 0 [m³]
    bulk_modulus_pa: float  #: βe, effective bulk modulus [Pa]
    moment_arm_m: float  #: h, cylinder moment arm about the knee [m]
    flow_gain_1: float  #: kq1 [m³/s per unit u per √Pa]
    flow_gain_2: float  #: kq2 [m³/s per unit u per √Pa]
    leakage_m3_s_pa: float  #: internal leakage coefficient, chamber 1 ↔ 2 [m³/(s·Pa)]
    laminar_dp_pa: float  #: pressure drop of the laminar/turbulent transition [Pa]; 0 = pure √ΔP
    spool_bandwidth_rad_s: float  #: first-order spool bandwidth [rad/s]; 0 = ideal valve x_v = u
    valve_limit: float  #: largest |u| and |x_v| [-]
    cavitation_pa: float  #: absolute pressure floor of both chambers [Pa]
    max_pressure_pa: float  #: pressure above which the run is declared diverged [Pa]
    coulomb_nm: float  #: A, Coulomb friction amplitude of the paper's A·S(q̇) [N·m]
    coulomb_slope_s_rad: float  #: slope of S(q̇) = (2/π)·atan(c·q̇), c [s/rad]; paper: 900
    null_leakage_m3_s_pa: float  #: valve null leakage, each metering edge P→A, A→T, P→B, B→T [m³/(s·Pa)]

    def __post_init__(self) -> None:
        _check(self, HYD_RANGES)
        if self.return_pressure_pa >= self.supply_pressure_pa:
            raise ParameterError(
                f"hyd_return_pressure_pa = {self.return_pressure_pa:g} must be below "
                f"hyd_supply_pressure_pa = {self.supply_pressure_pa:g}"
            )
        if self.area_2_m2 >= self.area_1_m2:
            raise ParameterError(
                f"hyd_area_2_m2 = {self.area_2_m2:g} must be smaller than hyd_area_1_m2 = "
                f"{self.area_1_m2:g} (single-rod cylinder: the rod takes annulus area)"
            )
        if self.cavitation_pa >= self.return_pressure_pa:
            raise ParameterError(
                f"hyd_cavitation_pa = {self.cavitation_pa:g} must be below "
                f"hyd_return_pressure_pa = {self.return_pressure_pa:g}"
            )
        if self.max_pressure_pa <= self.supply_pressure_pa:
            raise ParameterError(
                f"hyd_max_pressure_pa = {self.max_pressure_pa:g} must exceed "
                f"hyd_supply_pressure_pa = {self.supply_pressure_pa:g}"
            )

    # -- derived quantities -------------------------------------------------
    def chamber_volumes_m3(self, q_rad: float) -> tuple[float, float]:
        """V1, V2 [m³] at the knee angle q (:func:`chamber_volumes`)."""
        return chamber_volumes(
            q_rad, self.moment_arm_m, self.area_1_m2, self.area_2_m2, self.volume_1_m3, self.volume_2_m3
        )

    def q_limits_for_positive_volume_rad(self, min_fraction: float = 0.05) -> tuple[float, float]:
        """Joint range within which both chambers keep ≥ min_fraction of their q = 0 volume."""
        h = self.moment_arm_m
        q_hi = (1.0 - min_fraction) * self.volume_1_m3 / (self.area_1_m2 * h)
        q_lo = -(1.0 - min_fraction) * self.volume_2_m3 / (self.area_2_m2 * h)
        return q_lo, q_hi

    def hydraulic_stiffness_nm_rad(self, q_rad: float) -> float:
        """Oil-column torsional stiffness k_h = h²·βe·(A1²/V1 + A2²/V2) [N·m/rad]."""
        v1, v2 = self.chamber_volumes_m3(q_rad)
        return self.moment_arm_m**2 * self.bulk_modulus_pa * (self.area_1_m2**2 / v1 + self.area_2_m2**2 / v2)

    def as_numeric_dict(self) -> dict[str, float]:
        """The record keyed by its MJCF numeric names (for result.json)."""
        return {k: float(getattr(self, v)) for k, v in HYD_NUMERIC_FIELDS.items()}


HYD_RANGES: dict[str, Range] = {
    "supply_pressure_pa": Range(1e5, 5e7),
    "return_pressure_pa": Range(0.0, 5e7),
    "area_1_m2": Range(0.0, 1e-1, lo_open=True),
    "area_2_m2": Range(0.0, 1e-1, lo_open=True),
    "volume_1_m3": Range(0.0, 1e-1, lo_open=True),
    "volume_2_m3": Range(0.0, 1e-1, lo_open=True),
    "bulk_modulus_pa": Range(1e6, 3e9),
    "moment_arm_m": Range(0.0, 1.0, lo_open=True),
    "flow_gain_1": Range(0.0, 1e-3, lo_open=True),
    "flow_gain_2": Range(0.0, 1e-3, lo_open=True),
    "leakage_m3_s_pa": Range(0.0, 1e-9),
    "laminar_dp_pa": Range(0.0, 1e6),
    "spool_bandwidth_rad_s": Range(0.0, 1e5),
    "valve_limit": Range(0.0, 100.0, lo_open=True),
    "cavitation_pa": Range(0.0, 1e6),
    "max_pressure_pa": Range(0.0, 1e9, lo_open=True),
    "coulomb_nm": Range(0.0, 1e3),
    "coulomb_slope_s_rad": Range(0.0, 1e6, lo_open=True),
    "null_leakage_m3_s_pa": Range(0.0, 1e-9),
}


@dataclass(frozen=True)
class SensorParams:
    """How the hardware delivers measurements (sampled every ``sample_time_s``)."""

    sample_time_s: float = 0.01  #: ts, paper: 10 ms
    encoder_counts_per_rev: int = 4096  #: 12-bit encoder → 1.53 mrad; assumption (paper: "low accuracy")
    force_noise_nm: float = 0.05  #: 1σ white noise of the interaction-torque sensor [N·m]
    pressure_noise_pa: float = 5e3  #: 1σ white noise of each pressure transducer [Pa] (0.1 % of 5 MPa)
    velocity_filter_hz: float = 10.0  #: cut-off of the 1st-order filter after the backward difference [Hz]

    def __post_init__(self) -> None:
        _check(self, SENSOR_RANGES)
        if int(self.encoder_counts_per_rev) != self.encoder_counts_per_rev:
            raise ParameterError(
                f"SensorParams.encoder_counts_per_rev = {self.encoder_counts_per_rev!r} must be a whole number"
            )

    @property
    def encoder_resolution_rad(self) -> float:
        return 2.0 * math.pi / self.encoder_counts_per_rev


SENSOR_RANGES: dict[str, Range] = {
    "sample_time_s": Range(1e-4, 1.0),
    "encoder_counts_per_rev": Range(1.0, 2.0**32),
    "force_noise_nm": Range(0.0, 100.0),
    "pressure_noise_pa": Range(0.0, 1e7),
    "velocity_filter_hz": Range(0.0, 1e4, lo_open=True),
}
