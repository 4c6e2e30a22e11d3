"""What the controller believes about the plant: the paper's off-line estimate θ̂(0).

The paper (Experiment section) gives θ̂(0) = [1, 0, 3.4, 20.7, 1.5, 0.164, 0, 8.7e7, 0]
for θ = [K, Δ1n, 1/J, m·g·l_c/J, B/J, A/J, Δ3n, βe, Δ4n] (θ8 = βe, docs/notes.md §1).

Scaling note (force unit). The paper's force unit is not SI (its K̂ = 1 is inconsistent
with J = 0.294 kg·m²). Here every force is a torque about the knee in N·m and
θ̂1 = K̂ is chosen in SI, 45 N·m/rad by default: the plant's interface stiffness is 40 N·m/rad,
so the controller over-estimates it by 12.5 %. With θ̂1 in SI the high-level numbers of the
paper (k1 = 20 1/s, ω1 = 1, Γ1 = diag(0, 60)) carry over unchanged: θ̂2' = Γ·z1 with
z1 in N·m·s and θ2 in N·m, so Γ is in 1/s² whatever the force unit. The low-level scaling
is described in :mod:`exo_mj.control.motion_loops`.

θ7 = Δ3n and θ9 = Δ4n are not represented: both are zero in θ̂(0) and the reduced-order
model used for the design lumps them into θe (θ7 vanishes when Eq. 2 is differentiated
into Eq. 3; θ9 enters θe as −θ3·h·θ9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from exo_mj.params import HYD_RANGES, HydraulicParams, ParameterError, Range, _check
from exo_mj.params import chamber_volumes as _chamber_volumes
from exo_mj.params import no_load_velocity_gain as _no_load_velocity_gain

#: Fields copied from :class:`~exo_mj.params.HydraulicParams` by ``from_hydraulics``
#: (geometry and valve, which the designer knows from data sheets). βe is *not* copied: the
#: controller's βe is its own belief θ̂8.
GEOMETRY_FIELDS: tuple[str, ...] = (
    "moment_arm_m",
    "area_1_m2",
    "area_2_m2",
    "volume_1_m3",
    "volume_2_m3",
    "flow_gain_1",
    "flow_gain_2",
    "supply_pressure_pa",
    "return_pressure_pa",
    "valve_limit",
)

_THETA_RANGES: dict[str, Range] = {
    "stiffness_nm_rad": Range(0.0, 1e5, lo_open=True),
    "delta_1n_nm": Range(-1e5, 1e5),
    "inv_inertia_1_kg_m2": Range(0.0, 1e4, lo_open=True),
    "gravity_1_s2": Range(0.0, 1e5),
    "damping_1_s": Range(0.0, 1e5),
    "coulomb_1_s2": Range(0.0, 1e5),
    "bulk_modulus_pa": HYD_RANGES["bulk_modulus_pa"],
}


@dataclass(frozen=True)
class NominalModel:
    """The controller's model of the plant: geometry plus the off-line estimate θ̂(0).

    Build it with :meth:`from_hydraulics`. Geometry fields have the meaning and units of the
    same-named :class:`~exo_mj.params.HydraulicParams` fields.
    """

    moment_arm_m: float  #: h [m]
    area_1_m2: float  #: A1 [m²]
    area_2_m2: float  #: A2 [m²]
    volume_1_m3: float  #: Vh1, chamber-1 volume at q = 0 [m³]
    volume_2_m3: float  #: Vh2, chamber-2 volume at q = 0 [m³]
    flow_gain_1: float  #: kq1 [m³/s per unit u per √Pa]
    flow_gain_2: float  #: kq2 [m³/s per unit u per √Pa]
    supply_pressure_pa: float  #: Ps [Pa]
    return_pressure_pa: float  #: Pr [Pa]
    valve_limit: float  #: largest |u| [-]
    stiffness_nm_rad: float = 45.0  #: θ̂1 = K̂ [N·m/rad]; plant 40, so +12.5 % (module doc)
    delta_1n_nm: float = 0.0  #: θ̂2 = Δ̂1n, constant part of K·q_h + D1 [N·m]; paper: 0
    inv_inertia_1_kg_m2: float = 3.4  #: θ̂3 = 1/J [1/(kg·m²)]; paper: 3.4
    gravity_1_s2: float = 20.7  #: θ̂4 = m·g·l_c/J [1/s²]; paper: 20.7
    damping_1_s: float = 1.5  #: θ̂5 = B/J [1/s]; paper: 1.5 (not used by the reduced-order laws)
    coulomb_1_s2: float = 0.164  #: θ̂6 = A/J [1/s²]; paper: 0.164 (not used by the reduced-order laws)
    bulk_modulus_pa: float = 8.7e7  #: θ̂8 = β̂e [Pa]; paper: 8.7e7 (plant: 7e8)
    #: The fields of VECTOR_FIELDS as floats, for the functions at the end of this module.
    vector: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check(self, {**{k: HYD_RANGES[k] for k in GEOMETRY_FIELDS}, **_THETA_RANGES})
        object.__setattr__(self, "vector", tuple(float(getattr(self, k)) for k in VECTOR_FIELDS))

    @classmethod
    def from_hydraulics(cls, hyd: HydraulicParams, **overrides: Any) -> NominalModel:
        """Geometry from ``hyd`` (see GEOMETRY_FIELDS), θ̂(0) from the paper, then ``overrides``."""
        valid = {f.name for f in fields(cls) if f.init}
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise ParameterError(f"NominalModel has no field(s) {unknown}; valid fields are {sorted(valid)}")
        return cls(**{**{k: getattr(hyd, k) for k in GEOMETRY_FIELDS}, **overrides})

    def chamber_volumes_m3(self, x2_rad: float) -> tuple[float, float]:
        """V1 = Vh1 − A1·h·x2, V2 = Vh2 + A2·h·x2 [m³] (:func:`exo_mj.params.chamber_volumes`)."""
        return chamber_volumes(x2_rad, self.vector)

    def omega_n_sq_1_s2(self, x2_rad: float) -> float:
        """D(x2) = θ3·h·θ8·(A1²/V1·h + A2²/V2·h) + θ4·cos x2 [1/s²], the ω_n² of Eq. 4."""
        return omega_n_sq(x2_rad, self.vector)

    def sigma_phi2(self, x2_rad: float) -> tuple[float, float]:
        """(σ(x2) [1/m²], φ2(x2) [s²]) of Eq. 6, sharing one evaluation of D(x2)."""
        return sigma_phi2(x2_rad, self.vector)

    def sigma_1_m2(self, x2_rad: float) -> float:
        """σ(x2) = −θ3·h·θ8 / D(x2) [1/m²] (Eq. 6): velocity per unit load flow Q_L."""
        return self.sigma_phi2(x2_rad)[0]

    def phi2_s2(self, x2_rad: float) -> float:
        """φ2(x2) = 1 / D(x2) [s²] (Eq. 6): velocity per unit lumped disturbance θe."""
        return self.sigma_phi2(x2_rad)[1]

    def no_load_velocity_gain_rad_s(self) -> float:
        """The valve's no-load knee speed per unit command |q̇|/u [rad/s] (what C1's VF inverts;
        :func:`exo_mj.params.no_load_velocity_gain`)."""
        return _no_load_velocity_gain(
            self.moment_arm_m,
            self.area_1_m2,
            self.area_2_m2,
            self.flow_gain_1,
            self.flow_gain_2,
            self.supply_pressure_pa,
            self.return_pressure_pa,
        )

    def valve_gain_m2_s(
        self, x2_rad: float, p1_pa: float, p2_pa: float, opening_positive: bool, min_dp_pa: float
    ) -> float:
        """Q_L per unit u: A1/V1·kq1·√ΔP1 + A2/V2·kq2·√ΔP2 [m²/s] (denominator of Eq. 22).

        Branch by the sign of the opening (docs/notes.md §1): u ≥ 0 gives ΔP1 = Ps − P1,
        ΔP2 = P2 − Pr; u < 0 gives ΔP1 = P1 − Pr, ΔP2 = Ps − P2. Each ΔP is floored at
        ``min_dp_pa`` so that a noisy or intensified pressure reading near (or beyond) the
        orifice's zero cannot make the gain vanish.
        """
        return valve_gain(x2_rad, p1_pa, p2_pa, opening_positive, min_dp_pa, self.vector)


# -- the model on floats ------------------------------------------------------------------------
# The methods above and the control laws (the *_law functions of force_loop, motion_loops and
# cascade, compiled by numba in exo_mj.control.native) use these functions on
# NominalModel.vector: one source for each formula.  Squares are written x*x, never x**2:
# numba compiles x**2 to x*x while CPython calls libm pow, which differs in the last bit for
# a few inputs in 10⁴, and the two paths must agree bit for bit.

#: Fields of NominalModel.vector, in order (the N_* indices).
VECTOR_FIELDS: tuple[str, ...] = (*GEOMETRY_FIELDS, "inv_inertia_1_kg_m2", "gravity_1_s2", "bulk_modulus_pa")
N_H, N_A1, N_A2, N_VH1, N_VH2, N_KQ1, N_KQ2, N_PS, N_PR, N_LIMIT, N_INV_J, N_GRAV, N_BETA = range(13)


def chamber_volumes(x2_rad: float, n) -> tuple[float, float]:
    """V1, V2 [m³] at x2 (see NominalModel.chamber_volumes_m3); ``n`` = NominalModel.vector."""
    return _chamber_volumes(x2_rad, n[N_H], n[N_A1], n[N_A2], n[N_VH1], n[N_VH2])


def omega_n_sq(x2_rad: float, n) -> float:
    """D(x2) [1/s²] (see NominalModel.omega_n_sq_1_s2)."""
    v1, v2 = chamber_volumes(x2_rad, n)
    h = n[N_H]
    a1, a2 = n[N_A1], n[N_A2]
    return n[N_INV_J] * h * h * n[N_BETA] * (a1 * a1 / v1 + a2 * a2 / v2) + n[N_GRAV] * math.cos(x2_rad)


def sigma_phi2(x2_rad: float, n) -> tuple[float, float]:
    """(σ [1/m²], φ2 [s²]) at x2 (see NominalModel.sigma_phi2)."""
    d = omega_n_sq(x2_rad, n)
    return -n[N_INV_J] * n[N_H] * n[N_BETA] / d, 1.0 / d


def valve_gain(x2_rad: float, p1_pa: float, p2_pa: float, opening_positive: bool, min_dp_pa: float, n) -> float:
    """Q_L per unit u [m²/s] (see NominalModel.valve_gain_m2_s)."""
    ps, pr = n[N_PS], n[N_PR]
    if opening_positive:
        dp1, dp2 = ps - p1_pa, p2_pa - pr
    else:
        dp1, dp2 = p1_pa - pr, ps - p2_pa
    v1, v2 = chamber_volumes(x2_rad, n)
    return n[N_A1] / v1 * n[N_KQ1] * math.sqrt(max(dp1, min_dp_pa)) + n[N_A2] / v2 * n[N_KQ2] * math.sqrt(
        max(dp2, min_dp_pa)
    )
