"""Valve-controlled single-rod cylinder: paper Eq. 1 and the MuJoCo actuator plugin.

The equations (paper Eq. 1 with the errata of NOTES §1):

    V1/βe · Ṗ1 =  A1·h·q̇ + Q1 − QL,        V1 = Vh1 − A1·h·q
    V2/βe · Ṗ2 = −A2·h·q̇ − Q2 + QL,        V2 = Vh2 + A2·h·q
    QL = Cl·(P1 − P2)                        internal leakage, chamber 1 → 2
    x_v ≥ 0:  Q1 = kq1·x_v·g(Ps − P1),  Q2 = kq2·x_v·g(P2 − Pr)
    x_v < 0:  Q1 = kq1·x_v·g(P1 − Pr),  Q2 = kq2·x_v·g(Ps − P2)
    τ_cyl = −h·(A1·P1 − A2·P2)
    ẋ_v = ω_v·(sat(u) − x_v)    (x_v = sat(u) when ω_v = 0)

g is the *signed* orifice root, g(Δp) = sign(Δp)·√|Δp|, which lets flow reverse when a
chamber is intensified above Ps.  With a laminar region Δp_lam > 0 it is smoothed to

    g(Δp) = Δp · (Δp² + Δp_lam²)^(−1/4)

which is C∞, equals Δp/√Δp_lam near 0 (laminar, finite dQ/dP) and → sign(Δp)·√|Δp| for
|Δp| ≫ Δp_lam (turbulent).

Time stepping (one physics step of length dt, MuJoCo Euler):
  1. spool: backward Euler, x_v⁺ = (x_v + dt·ω_v·sat(u)) / (1 + dt·ω_v);
  2. pressures: one linearly-implicit (Rosenbrock–Euler) step of Eq. 1 at fixed q, q̇ and x_v⁺,
     (I − dt·∂f/∂P)·ΔP = dt·f(P), followed by the cavitation floor.  ∂Q/∂P ≤ 0 on every
     branch, so the step is unconditionally stable for the stiff orifice terms;
  3. the torque on the knee uses the *updated* pressures P⁺ ("symplectic" coupling, NOTES §2),
     so MuJoCo's velocity update sees τ(P⁺).
The plugin writes act_dot = (state⁺ − state)/dt, so MuJoCo's own explicit update of ``d.act``
lands exactly on the implicit step; the pressures therefore live in MuJoCo's state (keyframes,
``mj_getState``/``mj_setState``).

This module is the single source of truth for the hydraulic equations: the MuJoCo plugin,
the stiff scipy reference (:func:`eq1_rhs`) and the tests all call these functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .params import HydraulicParams

_TWO_OVER_PI = 2.0 / math.pi


def orifice_root(dp_pa: float, laminar_dp_pa: float) -> tuple[float, float]:
    """g(Δp) and dg/dΔp of the signed orifice root [√Pa, 1/√Pa] (see module docstring)."""
    if laminar_dp_pa > 0.0:
        s = dp_pa * dp_pa + laminar_dp_pa * laminar_dp_pa
        r = s**-0.25
        # d/dΔp [Δp·s^(-1/4)] = s^(-5/4)·(Δp²/2 + Δp_lam²)
        return dp_pa * r, r * (0.5 * dp_pa * dp_pa + laminar_dp_pa * laminar_dp_pa) / s
    a = abs(dp_pa)
    root = math.sqrt(a)
    # The pure root has an infinite slope at 0; 1 Pa caps it for the implicit step only.
    return math.copysign(root, dp_pa), 0.5 / math.sqrt(max(a, 1.0))


def valve_flows(xv: float, p1_pa: float, p2_pa: float, hp: HydraulicParams) -> tuple[float, float, float, float]:
    """Q1, Q2 [m³/s] (Eq. 1, signed root) and their slopes ∂Q1/∂P1, ∂Q2/∂P2 [m³/(s·Pa)]."""
    lam = hp.laminar_dp_pa
    if xv >= 0.0:
        g1, dg1 = orifice_root(hp.supply_pressure_pa - p1_pa, lam)
        g2, dg2 = orifice_root(p2_pa - hp.return_pressure_pa, lam)
        k1 = hp.flow_gain_1 * xv
        k2 = hp.flow_gain_2 * xv
        return k1 * g1, k2 * g2, -k1 * dg1, k2 * dg2
    g1, dg1 = orifice_root(p1_pa - hp.return_pressure_pa, lam)
    g2, dg2 = orifice_root(hp.supply_pressure_pa - p2_pa, lam)
    k1 = hp.flow_gain_1 * xv
    k2 = hp.flow_gain_2 * xv
    return k1 * g1, k2 * g2, k1 * dg1, -k2 * dg2


def pressure_rates(
    q_rad: float, qdot_rad_s: float, xv: float, p1_pa: float, p2_pa: float, hp: HydraulicParams
) -> tuple[float, float]:
    """Ṗ1, Ṗ2 [Pa/s] of Eq. 1, including internal leakage."""
    v1, v2 = hp.chamber_volumes_m3(q_rad)
    q1, q2, _, _ = valve_flows(xv, p1_pa, p2_pa, hp)
    ql = hp.leakage_m3_s_pa * (p1_pa - p2_pa)
    be = hp.bulk_modulus_pa
    sh = hp.moment_arm_m * qdot_rad_s
    return (
        be / v1 * (hp.area_1_m2 * sh + q1 - ql),
        be / v2 * (-hp.area_2_m2 * sh - q2 + ql),
    )


def spool_step(xv: float, u: float, dt_s: float, hp: HydraulicParams) -> float:
    """x_v after one backward-Euler step of ẋ_v = ω_v(sat(u) − x_v); sat(u) for an ideal valve."""
    lim = hp.valve_limit
    u_sat = lim if u > lim else (-lim if u < -lim else u)
    w = hp.spool_bandwidth_rad_s
    if w <= 0.0:
        return u_sat
    a = dt_s * w
    return (xv + a * u_sat) / (1.0 + a)


def pressure_step(
    q_rad: float,
    qdot_rad_s: float,
    xv: float,
    p1_pa: float,
    p2_pa: float,
    dt_s: float,
    hp: HydraulicParams,
) -> tuple[float, float]:
    """P1⁺, P2⁺ after one linearly-implicit Euler step of Eq. 1, clamped at the cavitation floor."""
    v1, v2 = hp.chamber_volumes_m3(q_rad)
    q1, q2, dq1, dq2 = valve_flows(xv, p1_pa, p2_pa, hp)
    cl = hp.leakage_m3_s_pa
    ql = cl * (p1_pa - p2_pa)
    c1 = hp.bulk_modulus_pa / v1
    c2 = hp.bulk_modulus_pa / v2
    sh = hp.moment_arm_m * qdot_rad_s
    f1 = c1 * (hp.area_1_m2 * sh + q1 - ql)
    f2 = c2 * (-hp.area_2_m2 * sh - q2 + ql)
    # (I − dt·J) ΔP = dt·f with J = ∂f/∂P (2×2, closed-form solve).
    a11 = 1.0 - dt_s * c1 * (dq1 - cl)
    a12 = -dt_s * c1 * cl
    a21 = -dt_s * c2 * cl
    a22 = 1.0 - dt_s * c2 * (-dq2 - cl)
    det = a11 * a22 - a12 * a21
    b1 = dt_s * f1
    b2 = dt_s * f2
    floor = hp.cavitation_pa
    p1n = p1_pa + (b1 * a22 - a12 * b2) / det
    p2n = p2_pa + (a11 * b2 - a21 * b1) / det
    return (p1n if p1n > floor else floor), (p2n if p2n > floor else floor)


def cylinder_torque_nm(p1_pa: float, p2_pa: float, hp: HydraulicParams) -> float:
    """τ = −h·(A1·P1 − A2·P2) [N·m] on the knee (Eq. 1)."""
    return -hp.moment_arm_m * (hp.area_1_m2 * p1_pa - hp.area_2_m2 * p2_pa)


def friction_torque_nm(qdot_rad_s: float, hp: HydraulicParams) -> float:
    """−A·S(q̇), S(q̇) = (2/π)·atan(c·q̇) [N·m] (Eq. 1; c = 900 s/rad in the paper)."""
    return -hp.coulomb_nm * _TWO_OVER_PI * math.atan(hp.coulomb_slope_s_rad * qdot_rad_s)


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


def natural_frequency_rad_s(q_rad: float, inertia_kgm2: float, hp: HydraulicParams) -> float:
    """Oil-column natural frequency ω_h = √(h²·βe·(A1²/V1 + A2²/V2)/J) [rad/s] (NOTES §2)."""
    return math.sqrt(hp.hydraulic_stiffness_nm_rad(q_rad) / inertia_kgm2)


def linear_damping_ratio(q_rad: float, inertia_kgm2: float, damping_nms: float, hp: HydraulicParams) -> float:
    """Damping ratio of the oil-column mode at a closed valve, from its linearisation.

    Uses the eigenvalues of the 3-state linear model (q̇, P1, P2) at x_v = 0 with viscous
    damping and internal leakage; the laminar valve null adds no flow at x_v = 0.  Returns ζ
    of the oscillatory pair.
    """
    v1, v2 = hp.chamber_volumes_m3(q_rad)
    h, a1, a2, be, cl = hp.moment_arm_m, hp.area_1_m2, hp.area_2_m2, hp.bulk_modulus_pa, hp.leakage_m3_s_pa
    jac = np.array(
        [
            [-damping_nms / inertia_kgm2, -h * a1 / inertia_kgm2, h * a2 / inertia_kgm2],
            [be / v1 * a1 * h, -be / v1 * cl, be / v1 * cl],
            [-be / v2 * a2 * h, be / v2 * cl, -be / v2 * cl],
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
    xv = spool_step(0.0, u_of_t(t_s), 0.0, hp)
    p1e = max(p1, hp.cavitation_pa)
    p2e = max(p2, hp.cavitation_pa)
    p1d, p2d = pressure_rates(q, qd, xv, p1e, p2e, hp)
    tau = (
        cylinder_torque_nm(p1e, p2e, hp)
        - gravity_nm * math.sin(q)
        - damping_nms * qd
        + friction_torque_nm(qd, hp)
    )
    return [qd, tau / inertia_kgm2, p1d, p2d]


@dataclass(frozen=True)
class PluginIds:
    """Indices the plugin needs, looked up by name once."""

    cylinder: int  #: actuator id of the cylinder
    friction: int  #: actuator id of the Coulomb friction term
    act_adr: int  #: first index of [P1, P2, x_v] in d.act
    qpos_adr: int  #: knee qpos index
    dof_adr: int  #: knee dof index


class HydraulicPlugin:
    """Installs the hydraulic actuator as MuJoCo ``mjcb_act_dyn``/``mjcb_act_bias`` callbacks.

    MuJoCo callbacks are process-global and are also invoked while a model compiles, so
    compile first and install inside the context manager only; only one plugin may be active
    per process.  Use::

        with HydraulicPlugin(model, data, hyd, ids):
            mujoco.mj_step(model, data, nstep=40)
    """

    _active: "HydraulicPlugin | None" = None

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, hp: HydraulicParams, ids: PluginIds):
        self.model = model
        self.data = data
        self.hp = hp
        self.ids = ids
        self.dt_s = float(model.opt.timestep)
        # Views bound once: the callbacks run every physics step.
        self._act = data.act
        self._act_dot = data.act_dot
        self._ctrl = data.ctrl
        self._qpos = data.qpos
        self._qvel = data.qvel
        self._tau_nm = 0.0

    # -- callbacks ----------------------------------------------------------
    def _act_dyn(self, m, d, act_id: int) -> float:
        if act_id != self.ids.cylinder:
            return 0.0
        ids = self.ids
        a = ids.act_adr
        hp = self.hp
        dt = self.dt_s
        # Python floats, not numpy scalars: arithmetic on the latter is ~3x slower.
        p1, p2, xv = self._act[a : a + 3].tolist()
        xv_new = spool_step(xv, self._ctrl.item(act_id), dt, hp)
        p1n, p2n = pressure_step(self._qpos.item(ids.qpos_adr), self._qvel.item(ids.dof_adr), xv_new, p1, p2, dt, hp)
        self._act_dot[a : a + 3] = ((p1n - p1) / dt, (p2n - p2) / dt, (xv_new - xv) / dt)
        # MuJoCo evaluates activation dynamics before actuator forces in every mj_forward, so
        # _act_bias below returns the torque of the *updated* pressures (symplectic coupling).
        self._tau_nm = cylinder_torque_nm(p1n, p2n, hp)
        return 0.0  # ignored by MuJoCo for actdim > 1

    def _act_bias(self, m, d, act_id: int) -> float:
        if act_id == self.ids.cylinder:
            return self._tau_nm
        if act_id == self.ids.friction:
            return friction_torque_nm(self._qvel.item(self.ids.dof_adr), self.hp)
        return 0.0

    # -- context manager ----------------------------------------------------
    def __enter__(self) -> "HydraulicPlugin":
        if HydraulicPlugin._active is not None:
            raise RuntimeError("another HydraulicPlugin is already installed in this process")
        if mujoco.get_mjcb_act_dyn() is not None or mujoco.get_mjcb_act_bias() is not None:
            raise RuntimeError("mjcb_act_dyn/mjcb_act_bias are already set by someone else")
        mujoco.set_mjcb_act_dyn(self._act_dyn)
        mujoco.set_mjcb_act_bias(self._act_bias)
        HydraulicPlugin._active = self
        return self

    def __exit__(self, *exc) -> None:
        mujoco.set_mjcb_act_dyn(None)
        mujoco.set_mjcb_act_bias(None)
        HydraulicPlugin._active = None
