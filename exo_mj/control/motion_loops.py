"""Low-level motion loops C1 (Eq. 25) and C2/C3 (Eqs. 16–23): make x2 = q track x2d.

All use x2 = ``meas.q_rad`` (the encoder) and z2 = x2 − x2d (Eq. 16), and return the valve
command saturated to ±valve_limit together with the unsaturated one.

Scaling note (low level). The paper's Γ2 = 2e3 is in units that cannot be recovered
(docs/notes.md §2: in SI φ2 ≈ 1/1200 s², so Γ2 = 2e3 would adapt far too slowly to matter). We fix the
linearised adaptation dynamics instead. With θ̃e = θ̂e − θe and the control law of Eq. 18,
ż2 = −k2·z2 − φ2·θ̃e and θ̃e' = Γ2·φ2·z2, i.e. s² + k2·s + Γ2·φ2² = 0. Choosing
Γ2 = γ2/φ̂2(0)² with γ2 = (k2/2)² puts both poles at −k2/2: with the default k2 = 10 1/s,
γ2 = 25 1/s² and the estimate settles in about a second (within seconds, like the estimates the
paper plots; the paper's k2 = 30 1/s with γ2 = 200 1/s² puts them at −10 and −20 1/s). Γ2 is in 1/s⁶.

Loop gain (low level). Both loops are designed on the reduced-order model, in which the valve
is a velocity source; the oil column they neglect is a resonance ω_h, ζ_h that a loop gain k
destabilises once k > 2·ζ_h·ω_h. The default k2 = 10 1/s (paper: 30) and C1's k_loop = 10 1/s
(paper: 50) follow from the data-sheet rig's oil column (class docstrings; docs/results.md
"Oil column"); the paper's gains are one ``--gain`` away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from exo_mj.control.base import check_smooth_terms, config_dict
from exo_mj.control.force_loop import ROBUST_OPTIONS
from exo_mj.control.nominal import N_LIMIT, N_PS, NominalModel, sigma_phi2, valve_gain
from exo_mj.control.projection import projected_update
from exo_mj.measurement import Measurement
from exo_mj.params import ParameterError, Range, _check

_POSITIVE = Range(0.0, math.inf, lo_open=True)
_NONNEG = Range(0.0, math.inf)
_TS = Range(0.0, 1.0, lo_open=True)


class MotionOutput(NamedTuple):
    z2_rad: float  #: z2 = x2 − x2d [rad]
    theta_hat_e: float  #: θ̂e used for this sample [rad/s³]; NaN for loops without one
    u_raw: float  #: command before saturation [-]
    u: float  #: command after saturation to ±valve_limit [-]


class MotionLoop(Protocol):
    """What :class:`~exo_mj.control.cascade.CascadeController` needs from a motion loop."""

    nominal: NominalModel
    sample_time_s: float

    def initial_state(self) -> Any: ...

    def step(self, state: Any, meas: Measurement, x2d_rad: float, x2d_dot_rad_s: float) -> tuple[Any, MotionOutput]: ...

    def config_dict(self) -> dict[str, Any]: ...


class PIDState(NamedTuple):
    z2_integral_rad_s: float  #: ∫z2 dt [rad·s]; stays 0 when ki = 0


@dataclass(frozen=True)
class PIDFeedforwardLoop:
    """C1, Eq. 25: u = kp·z2 − VF·ẋ2d (+ ki·∫z2 dt + kd·ż2, both off by default).

    Signs: u > 0 drives q̇ < 0, so z2 > 0 needs u > 0, and ẋ2d > 0 needs u < 0.

    Gains follow the valve. VF is the inverse of the valve's no-load velocity gain K_v
    (:meth:`NominalModel.no_load_velocity_gain_rad_s`, from the data-sheet flow gains the
    designer knows), and kp = k_loop·VF, so that the nominal tracking error decays at
    kp/VF = k_loop whatever the valve. The paper's kp = 30 1/rad, VF = 0.6 s/rad are this rule
    for its valve with k_loop = 50 1/s. The default k_loop = 10 1/s respects the oil column:
    a position loop around a velocity-source actuator with a resonance ω_h, ζ_h is stable only
    for k_loop < 2·ζ_h·ω_h (Routh), and the data-sheet rig's ω_h ≈ 98 rad/s with ζ_h ≈ 0.06–0.2
    in motion allows about 12–40 1/s; 10 1/s keeps a gain margin of at least about 1.2 and
    typically 2–4 (docs/results.md "Oil column"). Give ``kp_per_rad``/``vf_s_per_rad`` to set them
    directly. ż2 uses the velocity estimate ``meas.qdot_rad_s``. If ki > 0 the integral uses
    conditional integration: it is frozen while the valve saturates and z2 would drive u
    further into saturation.
    """

    nominal: NominalModel  #: supplies valve_limit and the flow gains behind VF
    sample_time_s: float = 0.01  #: ts [s]
    kp_per_rad: float | None = None  #: kp [1/rad]; None: k_loop·VF (paper: 30 for its valve)
    vf_s_per_rad: float | None = None  #: VF [s/rad]; None: 1/K_v of the nominal valve (paper: 0.6 for its valve)
    loop_gain_per_s: float = 10.0  #: k_loop = kp/VF [1/s] when kp is not given; paper 50 (class doc)
    ki_per_rad_s: float = 0.0  #: ki [1/(rad·s)]; the paper's C1 is a P + feedforward law
    kd_s_per_rad: float = 0.0  #: kd [s/rad]; off: the encoder is coarse (paper)
    #: (ts, kp, VF, ki, kd, valve_limit) as floats for :func:`pid_law`.
    law_params: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check(self, {"loop_gain_per_s": _NONNEG})
        if self.vf_s_per_rad is None:
            object.__setattr__(self, "vf_s_per_rad", 1.0 / self.nominal.no_load_velocity_gain_rad_s())
        if self.kp_per_rad is None:
            object.__setattr__(self, "kp_per_rad", self.loop_gain_per_s * self.vf_s_per_rad)
        _check(
            self,
            {
                "sample_time_s": _TS,
                "kp_per_rad": _NONNEG,
                "vf_s_per_rad": _NONNEG,
                "ki_per_rad_s": _NONNEG,
                "kd_s_per_rad": _NONNEG,
            },
        )
        object.__setattr__(
            self,
            "law_params",
            tuple(
                map(
                    float,
                    (
                        self.sample_time_s,
                        self.kp_per_rad,
                        self.vf_s_per_rad,
                        self.ki_per_rad_s,
                        self.kd_s_per_rad,
                        self.nominal.valve_limit,
                    ),
                )
            ),
        )

    def initial_state(self) -> PIDState:
        return PIDState(0.0)

    def step(
        self, state: PIDState, meas: Measurement, x2d_rad: float, x2d_dot_rad_s: float
    ) -> tuple[PIDState, MotionOutput]:
        z2, u_raw, u, integral = pid_law(
            meas.q_rad, meas.qdot_rad_s, x2d_rad, x2d_dot_rad_s, state.z2_integral_rad_s, self.law_params
        )
        return PIDState(integral), MotionOutput(z2, math.nan, u_raw, u)

    def config_dict(self) -> dict[str, Any]:
        return config_dict(self, exclude=("nominal",))


class ARCState(NamedTuple):
    theta_hat_e: float  #: θ̂e, estimate of the constant lumped disturbance [rad/s³]


@dataclass(frozen=True)
class ARCMotionLoop:
    """C2 (γ2 = 0, deterministic robust) and C3 (γ2 > 0, adaptive robust), Eqs. 16–23.

    Design model (Eq. 15): ẋ2 = σ(x2)·Q_L + φ2(x2)·θe + Δ̃e2, σ and φ2 from
    :class:`NominalModel` (Eq. 6). Per sample:

    * α2 = α2a + α2s1 + α2s2 (Eq. 18): α2a = (ẋ2d − φ2·θ̂e)/σ, α2s1 = −k2s1·z2/σ,
      k2s1 = g2·‖Γ2φ2‖² + k2, giving ż2 = −k2s1·z2 − φ2θ̃e + Δ̃e2 + σα2s2 (Eq. 20);
    * α2s2: ``"linear"`` (default, 0; the paper's experiments) or ``"smooth"``:
      α2s2 = −h2²/(4ε2)·z2/σ with h2 = |φ2|·θeM + δ2, θeM = 2·θe_max, δ2 ≥ sup|Δ̃e2|.
      It satisfies Eq. 19: z2·σ·α2s2 = −h2²z2²/(4ε2) ≤ 0, and with |θ̃e| ≤ θeM (projection),
      z2(−φ2θ̃e + Δ̃e2 + σα2s2) ≤ h2|z2| − h2²z2²/(4ε2) ≤ ε2;
    * u = α2 / (A1/V1·kq1·√|ΔP1| + A2/V2·kq2·√|ΔP2|) (Eq. 22) from the *measured* pressures,
      branch chosen by sign(α2) (docs/notes.md §1), each ΔP floored at min_dp_fraction·Ps;
    * θ̂e ← clip(θ̂e + ts·Proj(Γ2·τ2)), τ2 = ω2·φ2·z2 (Eq. 23), frozen while |u_raw| exceeds
      the valve limit: the plant then does not receive α2, so z2 no longer measures the
      parameter error and adapting on it would wind θ̂e up (anti-windup).

    Theorem A (Eq. 24): V_s2 = ω2z2²/2 ≤ e^(−λ2t)V_s2(0) + ω2ε2/λ2·(1 − e^(−λ2t)), λ2 = 2k2.

    Defaults: k2 = 10 1/s (paper 30; module note "Loop gain"), ω2 = 1, g2 = 0 (paper);
    γ2 = (k2/2)² = 25 1/s² (module scaling note); θe_max = 0.6 rad/s / φ̂2(0): 0.6 rad/s bounds
    the slowly varying velocity error φ2·θe that θe lumps together: it is what a leakage
    conductance of 2e-12 m³/(s·Pa) (ten times the data-sheet valve's spool leakage, a worn valve
    or seal) spills across the full Ps − Pr (2e-12·4.55e6/(A1·h) = 0.58 rad/s), and well above a
    25 % flow-gain error at the human's peak speeds (≈ 0.1 rad/s). min_dp_fraction = 0.02 keeps
    ΔP ≥ 92 kPa, so the valve gain cannot be taken as less than 1/5 of its mid-pressure value
    (√(2.28/0.092)).
    """

    nominal: NominalModel  #: σ, φ2, geometry, valve
    sample_time_s: float = 0.01  #: ts [s]
    k2_per_s: float = 10.0  #: k2 [1/s]; paper 30 (module note "Loop gain")
    omega2: float = 1.0  #: ω2, weight of V_s2 [-]; paper
    g2: float = 0.0  #: g2 ≥ 0, such that g2·‖Γ2φ2‖² is in 1/s [SI]; paper: 0
    gamma2_per_s2: float = 25.0  #: γ2 [1/s²], Γ2 = γ2/φ̂2(0)²; C3 25 = (k2/2)² (paper's k2: 200), C2 0
    theta_e_velocity_bound_rad_s: float = 0.6  #: φ̂2(0)·θe_max [rad/s]
    min_dp_fraction: float = 0.02  #: floor of each ΔP in Eq. 22, as a fraction of Ps [-]
    robust2: str = "linear"  #: α2s2 option, one of ROBUST_OPTIONS
    eps2_rad2_per_s: float | None = None  #: ε2 > 0 [rad²/s]; required by "smooth"
    delta2_rad_s: float | None = None  #: δ2 ≥ sup|Δ̃e2| [rad/s]; required by "smooth"
    gamma2_per_s6: float = field(init=False)  #: Γ2 [1/s⁶], derived
    theta_e_max_rad_s3: float = field(init=False)  #: θe_max [rad/s³], derived
    #: The configuration as floats for :func:`arc_law` (the AR_* indices).
    law_params: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check(
            self,
            {
                "sample_time_s": _TS,
                "k2_per_s": _POSITIVE,
                "omega2": _POSITIVE,
                "g2": _NONNEG,
                "gamma2_per_s2": _NONNEG,
                "theta_e_velocity_bound_rad_s": _POSITIVE,
                "min_dp_fraction": Range(0.0, 1.0, lo_open=True),
            },
        )
        if self.robust2 not in ROBUST_OPTIONS:
            raise ParameterError(f"ARCMotionLoop.robust2 = {self.robust2!r}; valid: {ROBUST_OPTIONS}")
        if self.robust2 == "smooth":
            check_smooth_terms(self, "eps2_rad2_per_s", "delta2_rad_s")
        phi2_0 = self.nominal.phi2_s2(0.0)
        object.__setattr__(self, "gamma2_per_s6", self.gamma2_per_s2 / phi2_0**2)
        object.__setattr__(self, "theta_e_max_rad_s3", self.theta_e_velocity_bound_rad_s / phi2_0)
        smooth = self.robust2 == "smooth"
        object.__setattr__(
            self,
            "law_params",
            tuple(
                map(
                    float,
                    (
                        self.sample_time_s,
                        self.k2_per_s,
                        self.omega2,
                        self.g2,
                        self.gamma2_per_s6,
                        self.theta_e_max_rad_s3,
                        self.min_dp_fraction,
                        1.0 if smooth else 0.0,
                        self.delta2_rad_s if smooth else math.nan,
                        self.eps2_rad2_per_s if smooth else math.nan,
                    ),
                )
            ),
        )

    def initial_state(self) -> ARCState:
        """θ̂e(0) = 0 (paper)."""
        return ARCState(0.0)

    def step(
        self, state: ARCState, meas: Measurement, x2d_rad: float, x2d_dot_rad_s: float
    ) -> tuple[ARCState, MotionOutput]:
        th_e = state.theta_hat_e
        z2, u_raw, u, th_next = arc_law(
            meas.q_rad, x2d_rad, x2d_dot_rad_s, meas.p1_pa, meas.p2_pa, th_e, self.law_params, self.nominal.vector
        )
        return ARCState(th_next), MotionOutput(z2, th_e, u_raw, u)

    def config_dict(self) -> dict[str, Any]:
        return {
            **config_dict(self, exclude=("nominal",)),
            "gamma2_per_s6": self.gamma2_per_s6,
            "theta_e_max_rad_s3": self.theta_e_max_rad_s3,
        }


# -- the laws on floats (the single source; numba compiles the same functions) ---------------


def pid_law(
    x2_rad: float, qdot_rad_s: float, x2d_rad: float, x2d_dot_rad_s: float, integral_rad_s: float, p
) -> tuple[float, float, float, float]:
    """One sample of C1 (see :class:`PIDFeedforwardLoop`): (z2, u_raw, u, ∫z2⁺)."""
    ts, kp, vf, ki, kd, limit = p[0], p[1], p[2], p[3], p[4], p[5]
    z2 = x2_rad - x2d_rad
    u_raw = kp * z2 - vf * x2d_dot_rad_s + ki * integral_rad_s + kd * (qdot_rad_s - x2d_dot_rad_s)
    winding_up = abs(u_raw) > limit and z2 * u_raw > 0.0
    if ki > 0.0 and not winding_up:
        integral_rad_s = integral_rad_s + ts * z2
    return z2, u_raw, min(max(u_raw, -limit), limit), integral_rad_s


# Indices of ARCMotionLoop.law_params.
AR_TS, AR_K2, AR_OMEGA2, AR_G2, AR_GAMMA2, AR_TH_MAX, AR_MIN_DP, AR_SMOOTH, AR_DELTA2, AR_EPS2 = range(10)


def arc_law(
    x2_rad: float, x2d_rad: float, x2d_dot_rad_s: float, p1_pa: float, p2_pa: float, theta_hat_e: float, p, n
) -> tuple[float, float, float, float]:
    """One sample of C2/C3 (see :class:`ARCMotionLoop`): (z2, u_raw, u, θ̂e⁺).

    ``p`` is ``ARCMotionLoop.law_params``, ``n`` is ``NominalModel.vector``.
    """
    z2 = x2_rad - x2d_rad
    sigma, phi2 = sigma_phi2(x2_rad, n)
    th_max = p[AR_TH_MAX]
    gamma2 = p[AR_GAMMA2]
    k2s = p[AR_K2]
    if p[AR_G2] != 0.0:
        g_phi = gamma2 * phi2  # ‖Γ2φ2‖², squared as x*x (see nominal.py)
        k2s += p[AR_G2] * (g_phi * g_phi)
    if p[AR_SMOOTH] != 0.0:
        h2 = abs(phi2) * 2.0 * th_max + p[AR_DELTA2]
        k2s += h2 * h2 / (4.0 * p[AR_EPS2])
    alpha2 = (x2d_dot_rad_s - phi2 * theta_hat_e - k2s * z2) / sigma
    gain = valve_gain(x2_rad, p1_pa, p2_pa, alpha2 >= 0.0, p[AR_MIN_DP] * n[N_PS], n)
    u_raw = alpha2 / gain
    limit = n[N_LIMIT]
    th_next = theta_hat_e
    if gamma2 != 0.0 and abs(u_raw) <= limit:  # frozen while saturated (anti-windup)
        rate = gamma2 * p[AR_OMEGA2] * phi2 * z2
        th_next = projected_update(theta_hat_e, rate, -th_max, th_max, p[AR_TS])
    return z2, u_raw, min(max(u_raw, -limit), limit), th_next
