"""Valve-controlled single-rod cylinder: paper Eq. 1 and the MuJoCo actuator plugin.

The equations (paper Eq. 1 with the errata of docs/notes.md §1):

    V1/βe · Ṗ1 =  A1·h·q̇ + Q1 − QL + QN1,  V1 = Vh1 − A1·h·q
    V2/βe · Ṗ2 = −A2·h·q̇ − Q2 + QL + QN2,  V2 = Vh2 + A2·h·q
    QL = Cl·(P1 − P2)                        internal (cross-piston) leakage, chamber 1 → 2
    QNi = Cn·(Ps − Pi) − Cn·(Pi − Pr)        valve null leakage into chamber i (P→i, i→T)
    x_v ≥ 0:  Q1 = kq1·x_v·g(Ps − P1),  Q2 = kq2·x_v·g(P2 − Pr)
    x_v < 0:  Q1 = kq1·x_v·g(P1 − Pr),  Q2 = kq2·x_v·g(Ps − P2)
    τ_cyl = −h·(A1·P1 − A2·P2)
    ẋ_v = ω_v·(sat(u) − x_v)    (x_v = sat(u) when ω_v = 0)

g is the *signed* orifice root, g(Δp) = sign(Δp)·√|Δp|, which lets flow reverse when a
chamber is intensified above Ps.  With a laminar region Δp_lam > 0 it is smoothed to

    g(Δp) = Δp · (Δp² + Δp_lam²)^(−1/4)

which is C∞, equals Δp/√Δp_lam near 0 (laminar, finite dQ/dP) and → sign(Δp)·√|Δp| for
|Δp| ≫ Δp_lam (turbulent).

Null leakage.  A real servo valve leaks across its metering lands (radial clearance, lap);
modelled as a constant laminar conductance Cn on each of the four edges, it drives both
chambers towards (Ps + Pr)/2 when the spool is centred (so a single-rod cylinder pushes with
−h·(A1 − A2)·(Ps + Pr)/2 and holding still needs a valve bias), and its flow-pressure
coefficient 2·Cn damps the oil-column mode, which a zero-lap valve with no leakage leaves
almost undamped (docs/notes.md §2).  Unlike cross-piston leakage it keeps the meter-in chamber
pressurised when the load overruns (no cavitation in fast flexion).

Time stepping (one physics step of length dt, MuJoCo Euler; docs/performance.md "The step"):
  1. spool: the exact solution with u held over the step (it is held for a whole control
     sample), x_v⁺ = s + (x_v − s)·e^(−ω_v·dt), s = sat(u), and its mean over the step
     x̄_v = s + (x_v − s)·(1 − e^(−ω_v·dt))/(ω_v·dt), which meters the flow of the step;
  2. kick: the knee velocity at the end of the step, as MuJoCo's Euler update will make it,
     q̇⁺ = q̇ + dt·(τ_cyl(P) + τ_other)/(M + dt·B), where τ_other = qfrc_passive − qfrc_bias +
     qfrc_applied + the Coulomb term, all computed when MuJoCo calls act_dyn; M is the knee's
     generalised inertia (constant: one hinge, rigid subtree) and B its joint damping, which
     MuJoCo's Euler takes implicitly;
  3. drift: the pressures advance with q̇⁺, at q + dt/2·q̇⁺ and x̄_v, by one step of the
     two-stage Rosenbrock method ROS2 (γ = 1 + 1/√2; L-stable for the stiff orifice terms and
     second order with any Jacobian: J. G. Verwer, E. J. Spee, J. G. Blom and W. Hundsdorfer,
     SIAM J. Sci. Comput. 20 (1999) 1456-1480), then the cavitation floor;
  4. the torque of the step is τ_cyl(P) of the pressures at its start.
This is the Störmer-Verlet (leapfrog) arrangement: the pressures are, like q, positions at the
step boundaries, q̇ is a half-step velocity, and MuJoCo's q⁺ = q + dt·q̇⁺ is the same drift;
it is second order and, for the oil column's conservative part, symplectic.  Forces MuJoCo
adds after the actuators are not in the kick: joint-limit (constraint) forces and Cartesian
``xfrc_applied`` (the viewer's perturbations).  While one acts, the pressures drift with a
velocity that misses it (first order in dt, and only then).  Two dissipative terms stay first
order: the joint damping (MuJoCo's implicit Euler) and the Coulomb term at the last step's
velocity; without them the step converges at second order (tests/test_plant.py).
The plugin writes act_dot = (state⁺ − state)/dt, so MuJoCo's own explicit update of ``d.act``
lands exactly on the step; the pressures therefore live in MuJoCo's state (keyframes,
``mj_getState``/``mj_setState``), and the step is a function of that state alone.

Single source of truth.  The equations live once, in the ``*_kernel`` functions below.  They
are plain Python on floats and take the parameters as a *parameter vector* ``prm`` (the
:class:`HydraulicParams` fields in declaration order, indexed by the ``I_*`` constants; see
:func:`param_vector`), so that the very same function objects can be compiled by numba
(:mod:`exo_mj.fastpath`).  The Python plugin, the native plugin, the stiff scipy reference
(:func:`eq1_rhs`) and the tests all call these kernels; the dataclass-taking functions
(:func:`pressure_step`, :func:`cylinder_torque_nm`, ...) are one-line conveniences around them.
The chamber volumes come from :func:`exo_mj.params.chamber_volumes`, which the controller's
nominal model uses too.  Importing this module never imports numba; the plugin is chosen by
:func:`exo_mj.model.make_plugin`, which knows both kinds.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields
from typing import ClassVar

import mujoco
import numpy as np

from .jit import native_usable, numba_available  # noqa: F401  (re-exported: the names used to live here)
from .params import HydraulicParams, chamber_volumes

_TWO_OVER_PI = 2.0 / math.pi

# -- parameter vector -------------------------------------------------------------------------
# Index of each HydraulicParams field in the parameter vector (declaration order; checked at
# import below).  Kernels read prm[I_...]: a tuple of floats on the Python path, a float64
# array on the compiled path.
I_SUPPLY_PRESSURE_PA = 0
I_RETURN_PRESSURE_PA = 1
I_AREA_1_M2 = 2
I_AREA_2_M2 = 3
I_VOLUME_1_M3 = 4
I_VOLUME_2_M3 = 5
I_BULK_MODULUS_PA = 6
I_MOMENT_ARM_M = 7
I_FLOW_GAIN_1 = 8
I_FLOW_GAIN_2 = 9
I_LEAKAGE_M3_S_PA = 10
I_LAMINAR_DP_PA = 11
I_SPOOL_BANDWIDTH_RAD_S = 12
I_VALVE_LIMIT = 13
I_CAVITATION_PA = 14
I_MAX_PRESSURE_PA = 15
I_COULOMB_NM = 16
I_COULOMB_SLOPE_S_RAD = 17
I_NULL_LEAKAGE_M3_S_PA = 18
N_PARAMS = 19

ParamVector = Sequence[float]

PARAM_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(HydraulicParams))
for _i, _name in enumerate(PARAM_FIELDS):
    if globals().get(f"I_{_name.upper()}") != _i:
        raise ImportError(f"hydraulics.I_{_name.upper()} must be {_i} (HydraulicParams field order changed)")
if len(PARAM_FIELDS) != N_PARAMS:
    raise ImportError(f"hydraulics.N_PARAMS = {N_PARAMS} but HydraulicParams has {len(PARAM_FIELDS)} fields")
del _i, _name


_VECTORS: dict[int, tuple[HydraulicParams, tuple[float, ...]]] = {}


def param_vector(hp: HydraulicParams) -> tuple[float, ...]:
    """The parameter vector of ``hp``: its fields as floats, in the order of the ``I_*`` indices.

    Memoised by identity (hashing the 18-field record would cost more than the equations);
    an entry keeps its record alive, so an id is never reused while it is cached.
    """
    hit = _VECTORS.get(id(hp))
    if hit is not None and hit[0] is hp:
        return hit[1]
    vec = tuple(float(getattr(hp, name)) for name in PARAM_FIELDS)
    if len(_VECTORS) >= 64:
        _VECTORS.clear()
    _VECTORS[id(hp)] = (hp, vec)
    return vec


# -- kernels: the equations, on floats ---------------------------------------------------------
def orifice_root(dp_pa: float, laminar_dp_pa: float) -> tuple[float, float]:
    """g(Δp) and dg/dΔp of the signed orifice root [√Pa, 1/√Pa] (see module docstring)."""
    if laminar_dp_pa > 0.0:
        s = dp_pa * dp_pa + laminar_dp_pa * laminar_dp_pa
        r = 1.0 / math.sqrt(math.sqrt(s))  # s^(-1/4); two correctly rounded roots, cheaper than pow
        # d/dΔp [Δp·s^(-1/4)] = s^(-5/4)·(Δp²/2 + Δp_lam²)
        return dp_pa * r, r * (0.5 * dp_pa * dp_pa + laminar_dp_pa * laminar_dp_pa) / s
    a = abs(dp_pa)
    root = math.sqrt(a)
    # The pure root has an infinite slope at 0; 1 Pa caps it for the implicit step only.
    return math.copysign(root, dp_pa), 0.5 / math.sqrt(max(a, 1.0))


def chamber_volumes_kernel(q_rad: float, prm: ParamVector) -> tuple[float, float]:
    """V1 = Vh1 − A1·h·q, V2 = Vh2 + A2·h·q [m³] (:func:`exo_mj.params.chamber_volumes`)."""
    return chamber_volumes(
        q_rad, prm[I_MOMENT_ARM_M], prm[I_AREA_1_M2], prm[I_AREA_2_M2], prm[I_VOLUME_1_M3], prm[I_VOLUME_2_M3]
    )


def valve_flows_kernel(xv: float, p1_pa: float, p2_pa: float, prm: ParamVector) -> tuple[float, float, float, float]:
    """Q1, Q2 [m³/s] (Eq. 1, signed root) and their slopes ∂Q1/∂P1, ∂Q2/∂P2 [m³/(s·Pa)]."""
    lam = prm[I_LAMINAR_DP_PA]
    k1 = prm[I_FLOW_GAIN_1] * xv
    k2 = prm[I_FLOW_GAIN_2] * xv
    if xv >= 0.0:
        g1, dg1 = orifice_root(prm[I_SUPPLY_PRESSURE_PA] - p1_pa, lam)
        g2, dg2 = orifice_root(p2_pa - prm[I_RETURN_PRESSURE_PA], lam)
        return k1 * g1, k2 * g2, -k1 * dg1, k2 * dg2
    g1, dg1 = orifice_root(p1_pa - prm[I_RETURN_PRESSURE_PA], lam)
    g2, dg2 = orifice_root(prm[I_SUPPLY_PRESSURE_PA] - p2_pa, lam)
    return k1 * g1, k2 * g2, k1 * dg1, -k2 * dg2


def null_leakage_kernel(p1_pa: float, p2_pa: float, prm: ParamVector) -> tuple[float, float]:
    """Null-leakage inflows QN1, QN2 [m³/s]: Cn·(Ps − Pi) − Cn·(Pi − Pr) = Cn·(Ps + Pr − 2·Pi)."""
    cn = prm[I_NULL_LEAKAGE_M3_S_PA]
    s = prm[I_SUPPLY_PRESSURE_PA] + prm[I_RETURN_PRESSURE_PA]
    return cn * (s - 2.0 * p1_pa), cn * (s - 2.0 * p2_pa)


def pressure_rates_kernel(
    q_rad: float, qdot_rad_s: float, xv: float, p1_pa: float, p2_pa: float, prm: ParamVector
) -> tuple[float, float]:
    """Ṗ1, Ṗ2 [Pa/s] of Eq. 1, including internal leakage."""
    v1, v2 = chamber_volumes_kernel(q_rad, prm)
    q1, q2, _, _ = valve_flows_kernel(xv, p1_pa, p2_pa, prm)
    ql = prm[I_LEAKAGE_M3_S_PA] * (p1_pa - p2_pa)
    n1, n2 = null_leakage_kernel(p1_pa, p2_pa, prm)
    be = prm[I_BULK_MODULUS_PA]
    sh = prm[I_MOMENT_ARM_M] * qdot_rad_s
    return (
        be / v1 * (prm[I_AREA_1_M2] * sh + q1 - ql + n1),
        be / v2 * (-prm[I_AREA_2_M2] * sh - q2 + ql + n2),
    )


def spool_step_kernel(xv: float, u: float, dt_s: float, prm: ParamVector) -> tuple[float, float]:
    """x_v at the end of a step of ẋ_v = ω_v(sat(u) − x_v) with u held, and its mean over the step
    (exact; both sat(u) for an ideal valve, ω_v = 0)."""
    lim = prm[I_VALVE_LIMIT]
    u_sat = lim if u > lim else (-lim if u < -lim else u)
    w = prm[I_SPOOL_BANDWIDTH_RAD_S]
    if w <= 0.0:
        return u_sat, u_sat
    a = dt_s * w
    return u_sat + (xv - u_sat) * math.exp(-a), u_sat + (xv - u_sat) * (-math.expm1(-a) / a)


#: γ of ROS2 (:func:`pressure_step_kernel`): 1 + 1/√2, the L-stable choice.
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


def pressure_step_kernel(
    q_rad: float, qdot_rad_s: float, xv: float, p1_pa: float, p2_pa: float, dt_s: float, prm: ParamVector
) -> tuple[float, float]:
    """P1⁺, P2⁺ after one ROS2 step of Eq. 1 at fixed q, q̇ and x_v, clamped at the cavitation floor.

    ROS2: W = I − γ·dt·J with J = ∂f/∂P at the start (2×2, closed-form solve), W·k1 = f(P),
    W·k2 = f(P + dt·k1) − 2·k1, P⁺ = P + dt·(3/2·k1 + 1/2·k2).  The stage P + dt·k1 is clamped
    at the floor too, since the orifice root is evaluated there.
    """
    v1, v2 = chamber_volumes_kernel(q_rad, prm)
    q1, q2, dq1, dq2 = valve_flows_kernel(xv, p1_pa, p2_pa, prm)
    cl = prm[I_LEAKAGE_M3_S_PA]
    n1, n2 = null_leakage_kernel(p1_pa, p2_pa, prm)
    dn = 2.0 * prm[I_NULL_LEAKAGE_M3_S_PA]  # −∂QNi/∂Pi
    c1 = prm[I_BULK_MODULUS_PA] / v1
    c2 = prm[I_BULK_MODULUS_PA] / v2
    piston1 = prm[I_AREA_1_M2] * prm[I_MOMENT_ARM_M] * qdot_rad_s
    piston2 = -prm[I_AREA_2_M2] * prm[I_MOMENT_ARM_M] * qdot_rad_s
    ql = cl * (p1_pa - p2_pa)
    f1 = c1 * (piston1 + q1 - ql + n1)
    f2 = c2 * (piston2 - q2 + ql + n2)
    g = ROS2_GAMMA * dt_s
    a11 = 1.0 - g * c1 * (dq1 - cl - dn)
    a12 = -g * c1 * cl
    a21 = -g * c2 * cl
    a22 = 1.0 - g * c2 * (-dq2 - cl - dn)
    det = a11 * a22 - a12 * a21
    k1 = (f1 * a22 - a12 * f2) / det
    k2 = (a11 * f2 - a21 * f1) / det
    floor = prm[I_CAVITATION_PA]
    s1 = p1_pa + dt_s * k1
    s2 = p2_pa + dt_s * k2
    s1 = s1 if s1 > floor else floor
    s2 = s2 if s2 > floor else floor
    r1, r2, _, _ = valve_flows_kernel(xv, s1, s2, prm)
    m1, m2 = null_leakage_kernel(s1, s2, prm)
    qls = cl * (s1 - s2)
    e1 = c1 * (piston1 + r1 - qls + m1) - 2.0 * k1
    e2 = c2 * (piston2 - r2 + qls + m2) - 2.0 * k2
    l1 = (e1 * a22 - a12 * e2) / det
    l2 = (a11 * e2 - a21 * e1) / det
    p1n = p1_pa + dt_s * (1.5 * k1 + 0.5 * l1)
    p2n = p2_pa + dt_s * (1.5 * k2 + 0.5 * l2)
    return (p1n if p1n > floor else floor), (p2n if p2n > floor else floor)


def cylinder_torque_kernel(p1_pa: float, p2_pa: float, prm: ParamVector) -> float:
    """τ = −h·(A1·P1 − A2·P2) [N·m] on the knee (Eq. 1)."""
    return -prm[I_MOMENT_ARM_M] * (prm[I_AREA_1_M2] * p1_pa - prm[I_AREA_2_M2] * p2_pa)


def friction_torque_kernel(qdot_rad_s: float, prm: ParamVector) -> float:
    """−A·S(q̇), S(q̇) = (2/π)·atan(c·q̇) [N·m] (Eq. 1; c = 900 s/rad in the paper)."""
    return -prm[I_COULOMB_NM] * _TWO_OVER_PI * math.atan(prm[I_COULOMB_SLOPE_S_RAD] * qdot_rad_s)


def actuator_update_kernel(
    q_rad: float,
    qdot_rad_s: float,
    u: float,
    p1_pa: float,
    p2_pa: float,
    xv: float,
    dt_s: float,
    inertia_kgm2: float,
    other_torque_nm: float,
    prm: ParamVector,
) -> tuple[float, float, float, float]:
    """One physics step of the actuator: (Ṗ1, Ṗ2, ẋ_v) as MuJoCo's act_dot, and the step's τ_cyl.

    Steps 1-4 of the module docstring.  ``inertia_kgm2``: M + dt·B of the knee (what MuJoCo's
    Euler divides by); ``other_torque_nm``: every other torque on the knee at the step's start
    [N·m].  The rates are (state⁺ − state)/dt, so MuJoCo's Euler update of ``d.act`` lands on
    the step.  Both plugins call exactly this.
    """
    xv_new, xv_mean = spool_step_kernel(xv, u, dt_s, prm)
    tau = cylinder_torque_kernel(p1_pa, p2_pa, prm)
    qdot_new = qdot_rad_s + dt_s * (tau + other_torque_nm) / inertia_kgm2
    p1n, p2n = pressure_step_kernel(q_rad + 0.5 * dt_s * qdot_new, qdot_new, xv_mean, p1_pa, p2_pa, dt_s, prm)
    return (p1n - p1_pa) / dt_s, (p2n - p2_pa) / dt_s, (xv_new - xv) / dt_s, tau


#: The kernels, innermost first: what exo_mj.fastpath compiles.
KERNELS = (
    chamber_volumes,
    orifice_root,
    chamber_volumes_kernel,
    valve_flows_kernel,
    null_leakage_kernel,
    pressure_rates_kernel,
    spool_step_kernel,
    pressure_step_kernel,
    cylinder_torque_kernel,
    friction_torque_kernel,
    actuator_update_kernel,
)


# -- the same equations on a HydraulicParams record ------------------------------------------
def pressure_rates(
    q_rad: float, qdot_rad_s: float, xv: float, p1_pa: float, p2_pa: float, hp: HydraulicParams
) -> tuple[float, float]:
    """:func:`pressure_rates_kernel` on a parameter record."""
    return pressure_rates_kernel(q_rad, qdot_rad_s, xv, p1_pa, p2_pa, param_vector(hp))


def spool_step(xv: float, u: float, dt_s: float, hp: HydraulicParams) -> tuple[float, float]:
    """:func:`spool_step_kernel` on a parameter record: (x_v at the end of the step, its mean)."""
    return spool_step_kernel(xv, u, dt_s, param_vector(hp))


def pressure_step(
    q_rad: float,
    qdot_rad_s: float,
    xv: float,
    p1_pa: float,
    p2_pa: float,
    dt_s: float,
    hp: HydraulicParams,
) -> tuple[float, float]:
    """:func:`pressure_step_kernel` on a parameter record."""
    return pressure_step_kernel(q_rad, qdot_rad_s, xv, p1_pa, p2_pa, dt_s, param_vector(hp))


def cylinder_torque_nm(p1_pa: float, p2_pa: float, hp: HydraulicParams) -> float:
    """:func:`cylinder_torque_kernel` on a parameter record."""
    return cylinder_torque_kernel(p1_pa, p2_pa, param_vector(hp))


def null_pressures(tau_cyl_nm: float, hp: HydraulicParams) -> tuple[float, float]:
    """Chamber pressures at which the cylinder exerts ``tau_cyl_nm`` at a matched valve's null.

    Solves −h·(A1·P1 − A2·P2) = τ together with P1 + P2 = Ps + Pr, the null condition
    √(Ps − P1) = √(P2 − Pr) of a valve with kq2/kq1 = A2/A1.  Used for the initial state
    (τ = the static holding torque); P1 is clamped to [Pr, Ps].
    """
    s = hp.supply_pressure_pa + hp.return_pressure_pa
    a1, a2 = hp.area_1_m2, hp.area_2_m2
    p1 = (-tau_cyl_nm / hp.moment_arm_m + a2 * s) / (a1 + a2)
    p1 = min(max(p1, hp.return_pressure_pa), hp.supply_pressure_pa)
    return p1, s - p1


def linear_damping_ratio(q_rad: float, inertia_kgm2: float, damping_nms: float, hp: HydraulicParams) -> float:
    """Damping ratio of the oil-column mode at a closed valve, from its linearisation.

    Uses the eigenvalues of the 3-state linear model (q̇, P1, P2) at x_v = 0 with viscous
    damping, internal leakage and valve null leakage (conductance 2·Cn from each chamber to
    a fixed pressure); the orifice terms carry no flow at x_v = 0.  Returns ζ of the
    oscillatory pair.
    """
    v1, v2 = hp.chamber_volumes_m3(q_rad)
    h, a1, a2, be, cl = hp.moment_arm_m, hp.area_1_m2, hp.area_2_m2, hp.bulk_modulus_pa, hp.leakage_m3_s_pa
    dn = 2.0 * hp.null_leakage_m3_s_pa
    jac = np.array(
        [
            [-damping_nms / inertia_kgm2, -h * a1 / inertia_kgm2, h * a2 / inertia_kgm2],
            [be / v1 * a1 * h, -be / v1 * (cl + dn), be / v1 * cl],
            [-be / v2 * a2 * h, be / v2 * cl, -be / v2 * (cl + dn)],
        ]
    )
    ev = np.linalg.eigvals(jac)
    osc = ev[np.abs(ev.imag) > 1e-9]
    if osc.size == 0:
        return 1.0
    lam = osc[0]
    return float(-lam.real / abs(lam))


def eq1_rhs(
    t_s: float,
    y: np.ndarray,
    u_of_t,
    hp: HydraulicParams,
    inertia_kgm2: float,
    gravity_nm: float,
    damping_nms: float,
) -> list[float]:
    """Right-hand side of the full-order Eq. 1 for y = [q, q̇, P1, P2] with an ideal valve.

    The reference model for the stiff-solver cross-check (scipy Radau): no human spring,
    no joint limits, x_v = sat(u(t)).
    """
    q, qd, p1, p2 = y
    prm = param_vector(hp)
    lim = hp.valve_limit
    xv = min(max(u_of_t(t_s), -lim), lim)  # ideal valve: x_v = sat(u), whatever the spool bandwidth
    p1e = max(p1, hp.cavitation_pa)
    p2e = max(p2, hp.cavitation_pa)
    p1d, p2d = pressure_rates_kernel(q, qd, xv, p1e, p2e, prm)
    tau = (
        cylinder_torque_kernel(p1e, p2e, prm)
        - gravity_nm * math.sin(q)
        - damping_nms * qd
        + friction_torque_kernel(qd, prm)
    )
    return [qd, tau / inertia_kgm2, p1d, p2d]


def knee_step_inertia(model: mujoco.MjModel, data: mujoco.MjData, dof: int) -> float:
    """M + dt·B of the knee dof [kg·m²]: the divisor of MuJoCo's Euler velocity update.

    M is the knee's generalised inertia (armature included), constant for a hinge whose
    subtree is rigid; B is its joint damping, which the Euler and implicitfast integrators
    take implicitly unless ``eulerdamp`` is disabled.  The kick of the hydraulic step needs
    the knee's row of M to be diagonal (no other dof in its subtree); a model where it is not
    is refused.  M is built at ``qpos0``, so that its value (constant, but rounded differently
    at other angles) does not depend on the state ``data`` happens to be in: MuJoCo's position
    stage runs on ``data`` at qpos0 and again at its own qpos, which it gets back (it calls no
    actuator callback; a scratch MjData would cost a millisecond per plugin).
    """
    saved = data.qpos.copy()
    data.qpos[:] = model.qpos0
    mujoco.mj_fwdPosition(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    data.qpos[:] = saved
    mujoco.mj_fwdPosition(model, data)
    row = np.delete(full[dof], dof)
    if np.any(np.abs(row) > 1e-12 * full[dof, dof]):
        raise ValueError(
            "the knee's generalised inertia couples to another dof; the hydraulic step needs a rigid shank"
        )
    damping = float(model.dof_damping[dof])
    euler = model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    if euler and model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP:
        damping = 0.0
    return float(full[dof, dof]) + float(model.opt.timestep) * damping


@dataclass(frozen=True)
class PluginIds:
    """Indices the plugin needs, looked up by name once."""

    cylinder: int  #: actuator id of the cylinder
    friction: int  #: actuator id of the Coulomb friction term
    act_adr: int  #: first index of [P1, P2, x_v] in d.act
    qpos_adr: int  #: knee qpos index
    dof_adr: int  #: knee dof index


_ForeignCounter = tuple[Callable[[], int], Callable[[int], None]]
#: (read, write) of each process-wide count of callbacks for an MjData no plugin is bound to:
#: the Python plugin's here, the native plugin's registered by exo_mj.fastpath on import.
_FOREIGN_COUNTERS: list[_ForeignCounter] = []


@contextlib.contextmanager
def loading_models() -> Iterator[None]:
    """Compile and validate models while plugins may be bound (used by :mod:`exo_mj.model`).

    MuJoCo invokes the actuator callbacks while it compiles a model, for scratch data of its
    own, and validation runs ``mj_forward`` on scratch MjData.  Native callbacks find no slot
    for those and apply nothing; inside this block such calls are not counted as foreign.  The
    bindings cannot call a *Python* callback for data that is being compiled (the compile fails
    with "Python exception raised"), so while Python plugins are bound the callbacks are
    uninstalled for the duration of the block and reinstalled after it.  In that time no
    hydraulics act on any MjData: load models in the thread that steps them (as the
    environments and the sweeps do), or use the native plugin, if other threads step.
    """
    saved = [(write, read()) for read, write in _FOREIGN_COUNTERS]
    python_bound = any(p.kind == "python" for p in HydraulicPlugin._bound.values())
    if python_bound:
        mujoco.set_mjcb_act_dyn(None)
        mujoco.set_mjcb_act_bias(None)
    try:
        yield
    finally:
        if python_bound:
            _install_python_callbacks()
        for write, value in saved:
            write(value)


class HydraulicPlugin:
    """Installs the hydraulic actuator as MuJoCo ``mjcb_act_dyn``/``mjcb_act_bias`` callbacks.

    One plugin is bound to one ``MjData`` (and its model's constants ``hp`` and ``ids``); any
    number of plugins, for MjData of the same or of different models, may be bound at the same
    time, and those MjData stepped in any interleaving: all state lives in each ``d.act`` and
    in the plugin of that data, so each gives the trajectory it gives alone, bit for bit.  Use::

        with HydraulicPlugin(model, data, hyd, ids):
            mujoco.mj_step(model, data, nstep=40)

    MuJoCo's callbacks are process-global, so the plugins share one pair of them: with one
    plugin bound, its own methods (no dispatch); with several, module functions that find the
    plugin of the ``d`` they are called for.  A callback for an MjData that no plugin is bound
    to (one stepped without a plugin, or a model compiled with raw MuJoCo inside the ``with``)
    applies no hydraulics and is counted; leaving the ``with`` then raises RuntimeError.
    :mod:`exo_mj.model` loads models while plugins are bound (:func:`loading_models`).
    Python and native plugins (:class:`exo_mj.fastpath.FastHydraulicPlugin`, same API and
    semantics) cannot be bound at the same time, since MuJoCo holds one callback of each kind.
    """

    #: Every bound plugin, by ``id`` of its MjData (each holds its data, so an id is not reused).
    _bound: ClassVar[dict[int, HydraulicPlugin]] = {}
    #: Callbacks of the Python plugins for an MjData no plugin is bound to, since import.
    _foreign_total: ClassVar[int] = 0
    #: Which MuJoCo callbacks this class installs (plugins of one kind only share a process).
    kind: ClassVar[str] = "python"

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, hp: HydraulicParams, ids: PluginIds):
        self.model = model
        self.data = data
        self.hp = hp
        self.ids = ids
        self.dt_s = float(model.opt.timestep)
        self._prm = param_vector(hp)
        #: M + dt·B of the knee [kg·m²]: what MuJoCo's Euler update divides the knee's torque by.
        self.step_inertia_kgm2 = knee_step_inertia(model, data, ids.dof_adr)
        # Views bound once: the callbacks run every physics step.
        self._act = data.act
        self._act_dot = data.act_dot
        self._ctrl = data.ctrl
        self._qpos = data.qpos
        self._qvel = data.qvel
        self._qfrc_passive = data.qfrc_passive
        self._qfrc_bias = data.qfrc_bias
        self._qfrc_applied = data.qfrc_applied
        self._tau_nm = 0.0
        self._friction_nm = 0.0
        self._foreign_at_enter: int | None = None  # the process-wide count when bound
        self._foreign = 0  # foreign calls while this plugin was bound (frozen on exit)

    # -- callbacks ----------------------------------------------------------
    def _act_dyn(self, m, d, act_id: int) -> float:
        if d is not self.data:
            HydraulicPlugin._foreign_total += 1
            return 0.0
        if act_id != self.ids.cylinder:
            return 0.0
        ids = self.ids
        a = ids.act_adr
        dt = self.dt_s
        # Python floats, not numpy scalars: arithmetic on the latter is ~3x slower.
        p1, p2, xv = self._act[a : a + 3].tolist()
        dof = ids.dof_adr
        qdot = self._qvel.item(dof)
        # The Coulomb term of this step, for the kick here and the friction actuator's bias.
        self._friction_nm = friction_torque_kernel(qdot, self._prm)
        # MuJoCo has run its position and velocity stages: the knee's other torques are known.
        other = (
            self._qfrc_passive.item(dof) - self._qfrc_bias.item(dof) + self._qfrc_applied.item(dof) + self._friction_nm
        )
        r1, r2, rv, tau = actuator_update_kernel(
            self._qpos.item(ids.qpos_adr),
            qdot,
            self._ctrl.item(act_id),
            p1,
            p2,
            xv,
            dt,
            self.step_inertia_kgm2,
            other,
            self._prm,
        )
        self._act_dot[a : a + 3] = (r1, r2, rv)
        # MuJoCo evaluates activation dynamics before actuator forces in every mj_forward;
        # _act_bias below returns the step's torque, τ_cyl of the pressures at its start, and
        # the Coulomb term computed above.
        self._tau_nm = tau
        return 0.0  # ignored by MuJoCo for actdim > 1

    def _act_bias(self, m, d, act_id: int) -> float:
        if d is not self.data:
            HydraulicPlugin._foreign_total += 1
            return 0.0
        if act_id == self.ids.cylinder:
            return self._tau_nm
        if act_id == self.ids.friction:
            return self._friction_nm
        return 0.0

    # -- installation (overridden by the native plugin) ---------------------
    @classmethod
    def _foreign_now(cls) -> int:
        return HydraulicPlugin._foreign_total

    def _install(self) -> None:
        _install_python_callbacks()

    def _uninstall(self) -> None:
        _install_python_callbacks()

    @property
    def bound(self) -> bool:
        """Whether this plugin is bound (inside its ``with``)."""
        return HydraulicPlugin._bound.get(id(self.data)) is self

    @property
    def foreign_calls(self) -> int:
        """Callbacks for an MjData no plugin is bound to, while this plugin was bound."""
        if self.bound and self._foreign_at_enter is not None:
            return self._foreign_now() - self._foreign_at_enter
        return self._foreign

    @staticmethod
    def bound_count() -> int:
        """How many plugins (of either kind) are bound in this process."""
        return len(HydraulicPlugin._bound)

    # -- context manager ----------------------------------------------------
    def __enter__(self) -> HydraulicPlugin:
        bound = HydraulicPlugin._bound
        other = bound.get(id(self.data))
        if other is not None:
            raise RuntimeError("a hydraulic plugin is already bound to this MjData; use one plugin per MjData")
        if bound:
            kind = next(iter(bound.values())).kind
            if kind != self.kind:
                raise RuntimeError(
                    f"a {kind} hydraulic plugin is bound in this process and this one is {self.kind}: MuJoCo has "
                    "one act_dyn/act_bias callback, so bind plugins of one kind at a time (make_plugin(fast=...))"
                )
        elif mujoco.get_mjcb_act_dyn() is not None or mujoco.get_mjcb_act_bias() is not None:
            raise RuntimeError("mjcb_act_dyn/mjcb_act_bias are already set by someone else")
        self._foreign_at_enter = self._foreign_now()
        bound[id(self.data)] = self
        try:
            self._install()
        except BaseException:
            del bound[id(self.data)]
            raise
        return self

    def __exit__(self, exc_type, *exc) -> None:
        try:
            foreign = self.foreign_calls
        finally:
            self._foreign = foreign
            del HydraulicPlugin._bound[id(self.data)]
            self._uninstall()
        if foreign and exc_type is None:
            raise RuntimeError(
                f"the hydraulic callbacks were invoked {foreign} time(s) for an MjData no plugin is bound to "
                "and applied no hydraulics there; bind a plugin to every MjData you step and compile models "
                "with exo_mj.model (or outside the plugin's 'with' block)"
            )
        # The pressure step is taken with the step the plugin was made for and MuJoCo adds
        # dt·act_dot with its own: an edit of opt.timestep while bound makes every later step wrong.
        if exc_type is None and float(self.model.opt.timestep) != self.dt_s:
            raise RuntimeError(
                f"the model's timestep changed from {self.dt_s:g} s to {float(self.model.opt.timestep):g} s while "
                "its hydraulic plugin was bound, so the pressures were integrated with the wrong step; set "
                "opt.timestep before making the plugin"
            )


def _dispatch(method: str) -> Callable[[object, object, int], float]:
    """A MuJoCo callback, for several Python plugins bound, that calls ``method`` of the plugin
    bound to ``d`` (and counts a call for an MjData no plugin is bound to)."""

    def callback(m, d, act_id: int) -> float:
        plugin = HydraulicPlugin._bound.get(id(d))
        if plugin is None:
            HydraulicPlugin._foreign_total += 1
            return 0.0
        return getattr(plugin, method)(m, d, act_id)

    return callback


_dispatch_act_dyn = _dispatch("_act_dyn")  #: mjcb_act_dyn with several Python plugins bound
_dispatch_act_bias = _dispatch("_act_bias")  #: mjcb_act_bias with several Python plugins bound


def _install_python_callbacks() -> None:
    """Point MuJoCo's callbacks at the bound Python plugins: none, the only one, or the dispatchers."""
    bound = list(HydraulicPlugin._bound.values())
    if not bound:
        mujoco.set_mjcb_act_dyn(None)
        mujoco.set_mjcb_act_bias(None)
    elif len(bound) == 1:
        mujoco.set_mjcb_act_dyn(bound[0]._act_dyn)
        mujoco.set_mjcb_act_bias(bound[0]._act_bias)
    else:
        mujoco.set_mjcb_act_dyn(_dispatch_act_dyn)
        mujoco.set_mjcb_act_bias(_dispatch_act_bias)


def _set_python_foreign(value: int) -> None:
    HydraulicPlugin._foreign_total = value


_FOREIGN_COUNTERS.append((HydraulicPlugin._foreign_now, _set_python_foreign))
