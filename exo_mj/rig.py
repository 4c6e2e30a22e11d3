"""The rig from component data: a servo valve as its data sheet describes it, and the figures
that characterise valve and oil column (null leakage, null pressure gain, oil-column mode).

Valve data sheet → plant coefficients (``models/README.md`` gives the sources of the default
valve's figures):

* **Flow gain.** A data sheet rates a servo valve by the flow Q_r at full input through the
  rated valve pressure drop Δp_r, the sum of the drops over the two metering lands in the
  flow path (P→A and B→T), with no load.  With the orifice law of Eq. 1 on each land,
  Q_r = k·√(Δp_r/2), so ``kq1 = Q_r/√(Δp_r/2)`` and ``kq2 = r·kq1`` with the port flow ratio r
  (1 for a symmetric spool, A2/A1 for an area-matched ratio spool).
* **Null leakage.** The data sheet's internal leakage at null is measured with the control
  ports blocked at a stated supply-to-tank pressure Δp_L; it includes the pilot stage's flow,
  which drains to tank without reaching the ports.  Each of the four metering edges is
  modelled as the laminar conductance Cn (``hydraulics`` module docstring); with blocked ports
  the two paths P→A→T and P→B→T are two Cn in series each, so the spool leakage is Cn·Δp_L and
  ``Cn = (Q_internal − Q_pilot)/Δp_L``.  Laminar edges scale the leakage linearly with pressure.
* **Spool dynamics.** The first-order spool model ẋ_v = ω_v·(u − x_v) has its −3 dB point at
  ω_v: ``ω_v = 2π·f_3dB``.

Figures reported in ``result.json`` → ``plant`` (:func:`valve_figures`):

* ``valve_rated_flow_l_min``: k·√(Δp_r/2) at u = 1, at the data sheet's Δp_r (70 bar total,
  the usual rating, when the model gives the coefficients directly);
* ``valve_null_leakage_l_min``: the flow through both edges of one port at null with the port
  blocked and the valve at Ps: Cn·(Ps − Pr)/2;
* ``valve_null_pressure_gain_pa``: blocked-port d(P_A − P_B)/du at u = 0, solved from the port
  flow balances with the orifice and leakage laws of the plant (:func:`blocked_port_pressures`);
* ``oil_column_rad_s``, ``oil_column_damping_ratio``: the oscillatory mode of the linearised
  knee + oil column at null, q = 0 (:func:`oil_column_mode`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import brentq

from .hydraulics import (
    cylinder_torque_kernel,
    friction_torque_kernel,
    null_pressures,
    param_vector,
    pressure_rates_kernel,
    valve_flows_kernel,
)
from .params import HydraulicParams, ParameterError, Range, _check, no_load_velocity_gain

#: Rating pressure drop assumed when a model gives the flow gains directly [Pa]: 70 bar total
#: (35 bar per land), the drop at which servo valves are usually rated.
STANDARD_RATED_DP_PA = 7.0e6
_L_MIN = 60_000.0  # (L/min) per (m³/s)

#: MJCF ``<numeric>`` names of a valve data sheet → :class:`ValveDatasheet` field.
DATASHEET_NUMERIC_FIELDS: dict[str, str] = {
    "valve_rated_flow_m3_s": "rated_flow_m3_s",
    "valve_rated_dp_pa": "rated_dp_pa",
    "valve_internal_leakage_m3_s": "internal_leakage_m3_s",
    "valve_pilot_flow_m3_s": "pilot_flow_m3_s",
    "valve_leakage_dp_pa": "leakage_dp_pa",
    "valve_bandwidth_hz": "bandwidth_hz",
    "valve_flow_ratio": "flow_ratio",
}
#: The plant coefficients a data sheet determines (they may not be given beside it).
DERIVED_NUMERICS: tuple[str, ...] = (
    "hyd_flow_gain_1",
    "hyd_flow_gain_2",
    "hyd_null_leakage_m3_s_pa",
    "hyd_spool_bandwidth_rad_s",
)


@dataclass(frozen=True)
class ValveDatasheet:
    """A servo valve as its data sheet gives it (SI).  Checked on creation."""

    rated_flow_m3_s: float  #: Q_r, flow at full input through the rated drop, no load [m³/s]
    rated_dp_pa: float  #: Δp_r, rated valve pressure drop, both lands together [Pa]
    internal_leakage_m3_s: float  #: total internal leakage at null, ports blocked, at leakage_dp_pa [m³/s]
    pilot_flow_m3_s: float  #: the part of it that is pilot-stage flow (never reaches the ports) [m³/s]
    leakage_dp_pa: float  #: supply-to-tank pressure of the leakage figure [Pa]
    bandwidth_hz: float  #: −3 dB frequency of the first-order spool model [Hz]; 0 = ideal valve
    flow_ratio: float = 1.0  #: kq2/kq1: 1 symmetric spool, A2/A1 area-matched ratio spool [-]

    def __post_init__(self) -> None:
        _check(self, _DATASHEET_RANGES)
        if self.pilot_flow_m3_s > self.internal_leakage_m3_s:
            raise ParameterError(
                f"valve_pilot_flow_m3_s = {self.pilot_flow_m3_s:g} exceeds valve_internal_leakage_m3_s = "
                f"{self.internal_leakage_m3_s:g}; the pilot flow is part of the internal leakage, valid range "
                f"[0, {self.internal_leakage_m3_s:g}]"
            )
        if self.internal_leakage_m3_s - self.pilot_flow_m3_s >= self.rated_flow_m3_s:
            raise ParameterError(
                f"valve spool leakage {self.internal_leakage_m3_s - self.pilot_flow_m3_s:g} m^3/s (internal "
                f"leakage less pilot flow) is not below the rated flow {self.rated_flow_m3_s:g} m^3/s; valid "
                f"range [0, {self.rated_flow_m3_s:g})"
            )

    def flow_gain(self) -> float:
        """k = Q_r/√(Δp_r/2) per metering edge [m³/s per unit u per √Pa]."""
        return self.rated_flow_m3_s / math.sqrt(0.5 * self.rated_dp_pa)

    def coefficients(self) -> dict[str, float]:
        """The plant coefficients, keyed by their MJCF ``<numeric>`` names (module docstring)."""
        k = self.flow_gain()
        return {
            "hyd_flow_gain_1": k,
            "hyd_flow_gain_2": self.flow_ratio * k,
            "hyd_null_leakage_m3_s_pa": (self.internal_leakage_m3_s - self.pilot_flow_m3_s) / self.leakage_dp_pa,
            "hyd_spool_bandwidth_rad_s": 2.0 * math.pi * self.bandwidth_hz,
        }


_DATASHEET_RANGES: dict[str, Range] = {
    "rated_flow_m3_s": Range(0.0, 1e-2, lo_open=True),  # up to 600 L/min
    "rated_dp_pa": Range(0.0, 1e8, lo_open=True),
    "internal_leakage_m3_s": Range(0.0, 1e-2),
    "pilot_flow_m3_s": Range(0.0, 1e-2),
    "leakage_dp_pa": Range(0.0, 1e8, lo_open=True),
    "bandwidth_hz": Range(0.0, 1e4),
    "flow_ratio": Range(0.0, 10.0, lo_open=True),
}


# -- valve figures ----------------------------------------------------------------------------
def _edge_flows(xv: float, p1_pa: float, p2_pa: float, hp: HydraulicParams) -> tuple[float, float]:
    """Inflows into chambers 1 and 2 from the valve alone (orifices + null leakage, no cylinder)."""
    cyl_free = replace(hp, leakage_m3_s_pa=0.0)
    v1, v2 = hp.chamber_volumes_m3(0.0)
    r1, r2 = pressure_rates_kernel(0.0, 0.0, xv, p1_pa, p2_pa, param_vector(cyl_free))
    return r1 * v1 / hp.bulk_modulus_pa, r2 * v2 / hp.bulk_modulus_pa


def blocked_port_pressures(xv: float, hp: HydraulicParams) -> tuple[float, float]:
    """Port pressures (P_A, P_B) [Pa] of the valve with both control ports blocked, at spool x_v.

    Each port's net inflow, orifice plus null leakage, is zero; each balance is monotonic in its
    own port pressure, so it is solved by bracketing on [Pr, Ps].  Needs null leakage > 0 (a
    leak-free valve's blocked ports have no defined pressure at null).
    """
    if hp.null_leakage_m3_s_pa <= 0.0:
        raise ParameterError("blocked-port pressures need hyd_null_leakage_m3_s_pa > 0")
    lo, hi = hp.return_pressure_pa, hp.supply_pressure_pa
    pa = brentq(lambda p: _edge_flows(xv, p, 0.5 * (lo + hi), hp)[0], lo, hi, xtol=1e-6, rtol=1e-14)
    pb = brentq(lambda p: _edge_flows(xv, 0.5 * (lo + hi), p, hp)[1], lo, hi, xtol=1e-6, rtol=1e-14)
    return pa, pb


def null_pressure_gain_pa(hp: HydraulicParams, du: float = 1e-5) -> float:
    """Blocked-port pressure gain d(P_A − P_B)/du at null [Pa per unit u] (central difference).

    Infinite for a leak-free valve.  ``du`` stays far inside the pressure-metering region (a
    servo valve saturates the blocked-port pressure within a few per cent of input).
    """
    if hp.null_leakage_m3_s_pa <= 0.0:
        return math.inf
    pa_p, pb_p = blocked_port_pressures(du, hp)
    pa_m, pb_m = blocked_port_pressures(-du, hp)
    return ((pa_p - pb_p) - (pa_m - pb_m)) / (2.0 * du)


def valve_figures(hp: HydraulicParams, rated_dp_pa: float | None = None) -> dict[str, float]:
    """Data-sheet figures of the plant's valve (module docstring), for result.json → plant."""
    dp = STANDARD_RATED_DP_PA if rated_dp_pa is None else rated_dp_pa
    gain = null_pressure_gain_pa(hp)
    return {
        "valve_rated_dp_pa": dp,
        "valve_rated_flow_l_min": hp.flow_gain_1 * math.sqrt(0.5 * dp) * _L_MIN,
        "valve_null_leakage_l_min": hp.null_leakage_m3_s_pa
        * 0.5
        * (hp.supply_pressure_pa - hp.return_pressure_pa)
        * _L_MIN,
        "valve_null_pressure_gain_pa": gain,
        #: the same, as data sheets state it: per cent of Ps per 1 % of input
        "valve_null_pressure_gain_pct_ps_per_pct": gain * 0.01 / hp.supply_pressure_pa * 100.0,
        "valve_velocity_gain_rad_s": no_load_velocity_gain_rad_s(hp),
    }


def no_load_velocity_gain_rad_s(hp: HydraulicParams) -> float:
    """No-load knee speed per unit of valve command [rad/s per unit u]
    (:func:`exo_mj.params.no_load_velocity_gain`); the paper's velocity feed-forward VF is the
    inverse of this gain."""
    return no_load_velocity_gain(
        hp.moment_arm_m,
        hp.area_1_m2,
        hp.area_2_m2,
        hp.flow_gain_1,
        hp.flow_gain_2,
        hp.supply_pressure_pa,
        hp.return_pressure_pa,
    )


# -- equilibria and the oil-column mode --------------------------------------------------------
def pressure_equilibrium(hp: HydraulicParams, q_rad: float, xv: float, qdot_rad_s: float = 0.0) -> tuple[float, float]:
    """Chamber pressures (P1, P2) [Pa] at which Ṗ1 = Ṗ2 = 0 for a held spool x_v at (q, q̇).

    Each chamber's net inflow (orifice, null leakage, piston flow, cross-piston leakage) falls
    monotonically with its own pressure, so each is solved by bracketing with the other held,
    alternating until both settle (Gauss–Seidel; the cross-piston term couples them weakly).
    With no leakage at all and x_v = 0 the pressures are undetermined; then the zero-load null
    pressures of :func:`exo_mj.hydraulics.null_pressures` are returned.
    """
    if hp.null_leakage_m3_s_pa == 0.0 and hp.leakage_m3_s_pa == 0.0 and xv == 0.0:
        return null_pressures(0.0, hp)
    prm = param_vector(hp)
    lo, hi = hp.cavitation_pa, hp.max_pressure_pa

    def solve(i: int, other: float) -> float:
        def rate(p: float) -> float:
            pair = (p, other) if i == 0 else (other, p)
            return pressure_rates_kernel(q_rad, qdot_rad_s, xv, pair[0], pair[1], prm)[i]

        if rate(lo) <= 0.0:
            return lo  # the chamber empties faster than the valve fills it: at the cavitation floor
        if rate(hi) >= 0.0:
            raise ParameterError(
                f"no pressure equilibrium below hyd_max_pressure_pa for x_v = {xv:g} at q = {q_rad:g} rad, "
                f"qdot = {qdot_rad_s:g} rad/s"
            )
        return brentq(rate, lo, hi, xtol=1e-6, rtol=1e-15)

    p1, p2 = null_pressures(0.0, hp)
    for _ in range(500):
        p1n = solve(0, p2)
        p2n = solve(1, p1n)
        done = abs(p1n - p1) < 1e-3 and abs(p2n - p2) < 1e-3
        p1, p2 = p1n, p2n
        if done:
            return p1, p2
    raise ParameterError(f"the pressure equilibrium for x_v = {xv:g} at q = {q_rad:g} rad did not settle")


@dataclass(frozen=True)
class OilColumnMode:
    """The oscillatory mode of the linearised knee + oil column at an operating point."""

    frequency_rad_s: float  #: |λ| of the oscillatory eigenvalue pair [rad/s]
    damping_ratio: float  #: ζ = −Re λ/|λ| [-]
    undamped_rad_s: float  #: |λ| with every damping term removed, √((k_h + m·g·l_c·cos q)/J) [rad/s]
    q_rad: float
    qdot_rad_s: float
    u: float  #: held valve command (spool) [-]
    #: How much ζ drops when one damping term alone is removed, by term: which physical terms
    #: supply the damping (the drops need not add up to ζ; the terms interact).
    damping_by_term: dict[str, float]


#: The damping terms of the linearised model (see :func:`oil_column_mode`).
DAMPING_TERMS = (
    "viscous_friction",
    "coulomb_slope",
    "valve_flow_pressure",
    "valve_null_leakage",
    "cross_piston_leakage",
)


def _linear_model(
    hp: HydraulicParams,
    inertia_kgm2: float,
    gravity_nm: float,
    damping_nms: float,
    q: float,
    qd: float,
    xv: float,
    p1: float,
    p2: float,
    drop: str | None = None,
) -> np.ndarray:
    """A of ẋ = A·x for x = [δq, δq̇, δP1, δP2] about an equilibrium of Eq. 1 (Ṗ1 = Ṗ2 = 0).

    The valve's flow-pressure coefficients Kc_i = −∂Q_i/∂P_i come from the orifice law at the
    held spool; leakage adds Cl (piston) and 2·Cn (valve null, both edges of a port); friction
    adds B and the slope of A·S(q̇).  ``drop`` removes one of DAMPING_TERMS.
    """
    prm = param_vector(hp)
    h, a1, a2, be = hp.moment_arm_m, hp.area_1_m2, hp.area_2_m2, hp.bulk_modulus_pa
    v1, v2 = hp.chamber_volumes_m3(q)
    _, _, dq1, dq2 = valve_flows_kernel(xv, p1, p2, prm)
    kc1, kc2 = -dq1, dq2  # Q1 enters chamber 1, Q2 leaves chamber 2: both conductances are >= 0
    cs = hp.coulomb_slope_s_rad
    terms = {
        "viscous_friction": damping_nms,
        "coulomb_slope": hp.coulomb_nm * (2.0 / math.pi) * cs / (1.0 + (cs * qd) ** 2),
        "valve_flow_pressure": 1.0,
        "valve_null_leakage": 2.0 * hp.null_leakage_m3_s_pa,
        "cross_piston_leakage": hp.leakage_m3_s_pa,
    }
    if drop is not None:
        terms[drop] = 0.0
    kv = terms["valve_flow_pressure"]
    g1 = kv * kc1 + terms["valve_null_leakage"]  # total outflow conductance of chamber 1 to fixed pressures
    g2 = kv * kc2 + terms["valve_null_leakage"]
    cl = terms["cross_piston_leakage"]
    c1, c2 = be / v1, be / v2
    j = inertia_kgm2
    return np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [
                -gravity_nm * math.cos(q) / j,
                -(terms["viscous_friction"] + terms["coulomb_slope"]) / j,
                -h * a1 / j,
                h * a2 / j,
            ],
            [0.0, c1 * a1 * h, -c1 * (g1 + cl), c1 * cl],
            [0.0, -c2 * a2 * h, c2 * cl, -c2 * (g2 + cl)],
        ]
    )


def _mode(a: np.ndarray) -> tuple[float, float]:
    ev = np.linalg.eigvals(a)
    osc = ev[np.abs(ev.imag) > 1e-9 * np.abs(ev).max()]
    if osc.size == 0:
        return math.nan, 1.0
    lam = osc[np.argmax(np.abs(osc.imag))]
    return float(abs(lam)), float(-lam.real / abs(lam))


def operating_point(
    hp: HydraulicParams, gravity_nm: float, damping_nms: float, q_rad: float, qdot_rad_s: float = 0.0
) -> tuple[float, float, float]:
    """(u, P1, P2) of steady motion at q̇ (holding: q̇ = 0) at angle q: Ṗ1 = Ṗ2 = 0 and no
    acceleration (the cylinder balances gravity, viscous and Coulomb friction).

    The cylinder torque at the pressure equilibrium falls monotonically with u (u > 0 feeds
    chamber 1, which pushes towards −q); the bracket grows from u = 0 until it holds the root.
    """
    prm = param_vector(hp)
    need = gravity_nm * math.sin(q_rad) + damping_nms * qdot_rad_s - friction_torque_kernel(qdot_rad_s, prm)

    def torque_error(u: float) -> float:
        p1, p2 = pressure_equilibrium(hp, q_rad, u, qdot_rad_s)
        return cylinder_torque_kernel(p1, p2, prm) - need

    lim = hp.valve_limit
    a = b = 0.0
    step = 1e-6 * lim
    fa = fb = torque_error(0.0)
    while fa * fb > 0.0:
        if step > lim:
            raise ParameterError(f"the valve cannot hold q = {q_rad:g} rad at qdot = {qdot_rad_s:g} rad/s")
        a, b = (a, min(b + step, lim)) if fa > 0.0 else (max(a - step, -lim), b)
        fa, fb = torque_error(a), torque_error(b)
        step *= 2.0
    u = a if fa == 0.0 else (b if fb == 0.0 else brentq(torque_error, a, b, xtol=1e-14, rtol=1e-12))
    p1, p2 = pressure_equilibrium(hp, q_rad, u, qdot_rad_s)
    return float(u), p1, p2


def oil_column_mode(
    hp: HydraulicParams,
    inertia_kgm2: float,
    gravity_nm: float,
    damping_nms: float,
    q_rad: float = 0.0,
    qdot_rad_s: float | None = None,
) -> OilColumnMode:
    """Frequency and damping of the oil-column mode, linearised about an operating point.

    ``qdot_rad_s=None``: at null, the valve centred (u = 0) with the chamber pressures its
    leakage settles to, the knee still (the figure describes valve and oil column, as a data
    sheet would; gravity's stiffness m·g·l_c·cos q is included).  A number: steady motion
    (holding, for 0.0) at q with the valve command that balances the load
    (:func:`operating_point`).  The smooth Coulomb term −A·S(q̇) enters through its slope
    A·(2/π)·c/(1 + (c·q̇)²), large at q̇ = 0, so at rest it describes small oscillations only.
    """
    if qdot_rad_s is None:
        u, qd = 0.0, 0.0
        p1, p2 = pressure_equilibrium(hp, q_rad, 0.0, 0.0)
    else:
        qd = qdot_rad_s
        u, p1, p2 = operating_point(hp, gravity_nm, damping_nms, q_rad, qd)
    args = (hp, inertia_kgm2, gravity_nm, damping_nms, q_rad, qd, u, p1, p2)
    w, z = _mode(_linear_model(*args))
    conservative = _linear_model(*args)
    conservative[1, 1] = 0.0
    conservative[2, 2] = conservative[3, 3] = conservative[2, 3] = conservative[3, 2] = 0.0
    w0, _ = _mode(conservative)
    by_term = {t: z - _mode(_linear_model(*args, drop=t))[1] for t in DAMPING_TERMS}
    return OilColumnMode(w, z, w0, q_rad, qd, u, by_term)
