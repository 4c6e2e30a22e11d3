"""The paper's cascade (force loop → reference filter → motion loop) and the Set1 tracker.

:func:`make_controller` builds the paper's combinations by name: high ∈ {"fdrc", "farc"}
(or None for Set1 tracking), low ∈ {"c1", "c2", "c3"}.
"""

from __future__ import annotations

from collections.abc import Callable
import math
from dataclasses import fields
from typing import Any, NamedTuple

from exo_mj.control.base import config_dict, jsonable, nan_diagnostics
from exo_mj.control.force_loop import ForceLoop, ForceLoopOutput, ForceLoopState
from exo_mj.control.motion_loops import ARCMotionLoop, MotionLoop, MotionOutput, PIDFeedforwardLoop
from exo_mj.control.nominal import NominalModel
from exo_mj.control.reference_filter import FilterState, ReferenceFilter
from exo_mj.measurement import Measurement
from exo_mj.params import HydraulicParams, ParameterError

#: Keys of ``diagnostics()`` for both controllers of this module (NaN where a loop is absent).
DIAGNOSTIC_NAMES: tuple[str, ...] = (
    "x1",  # ∫ f_hm dt [N·m·s]
    "z1",  # x1 − x1d [N·m·s]
    "alpha1",  # force-loop position command [rad]
    "x2d",  # motion reference [rad]
    "x2d_dot",  # [rad/s]
    "z2",  # q − x2d [rad]
    "theta_hat_1",  # K̂ [N·m/rad]
    "theta_hat_2",  # Δ̂1n [N·m]
    "theta_hat_e",  # θ̂e [rad/s³]
    "u_raw",  # valve command before saturation [-]
    "u",  # after saturation [-]
)

Reference = Callable[[float], tuple[float, float]]  #: t [s] → (x2d [rad], ẋ2d [rad/s])


_NAN = math.nan


def _diagnostics(
    force: ForceLoopOutput | None, x2d: float, x2d_dot: float, motion: MotionOutput
) -> dict[str, float]:
    """The DIAGNOSTIC_NAMES dict of one update (built directly: it runs every sample)."""
    if force is None:
        x1 = z1 = alpha1 = th1 = th2 = _NAN
    else:
        x1, z1, alpha1, th1, th2 = force
    return {
        "x1": x1, "z1": z1, "alpha1": alpha1, "x2d": x2d, "x2d_dot": x2d_dot,
        "z2": motion.z2_rad, "theta_hat_1": th1, "theta_hat_2": th2,
        "theta_hat_e": motion.theta_hat_e, "u_raw": motion.u_raw, "u": motion.u,
    }  # fmt: skip


class CascadeState(NamedTuple):
    """All changing state of a :class:`CascadeController`."""

    force: ForceLoopState
    filter: FilterState
    motion: Any  #: the motion loop's own state record


class CascadeController:
    """Force loop (Eqs. 7–14) → reference filter → motion loop (Eqs. 16–23 or 25).

    Per update: x1 integrates f_hm, the force loop gives α1, the filter turns α1 into
    (x2d, ẋ2d), and the motion loop gives u. All three components must share one sample
    time and one :class:`NominalModel`.
    """

    diagnostic_names = DIAGNOSTIC_NAMES

    def __init__(
        self, force_loop: ForceLoop, reference_filter: ReferenceFilter, motion_loop: MotionLoop
    ) -> None:
        ts = {force_loop.sample_time_s, reference_filter.sample_time_s, motion_loop.sample_time_s}
        if len(ts) != 1:
            raise ParameterError(f"CascadeController: components disagree on sample_time_s: {ts}")
        if force_loop.nominal != motion_loop.nominal:
            raise ParameterError("CascadeController: force and motion loops need the same NominalModel")
        self.force_loop, self.reference_filter, self.motion_loop = (
            force_loop, reference_filter, motion_loop,
        )
        self.state: CascadeState | None = None
        self._saturated = False
        self._diag = nan_diagnostics(DIAGNOSTIC_NAMES)

    def reset(self, meas: Measurement) -> None:
        """x1 = 0, β̂ = β̂(0) (see ForceLoop), filter at rest at the measured q, θ̂e = 0."""
        self._saturated = False
        self.state = CascadeState(
            self.force_loop.initial_state(meas.q_rad, meas.f_hm_nm),
            self.reference_filter.initial_state(meas.q_rad),
            self.motion_loop.initial_state(),
        )
        self._diag = nan_diagnostics(DIAGNOSTIC_NAMES)

    def update(self, meas: Measurement) -> float:
        if self.state is None:
            raise RuntimeError("CascadeController.update called before reset")
        # Anti-windup: hold β̂ while the previous command saturated.
        force_state, force = self.force_loop.step(
            self.state.force, meas.t_s, meas.f_hm_nm, adapt=not self._saturated
        )
        ref = self.reference_filter.step(self.state.filter, force.alpha1_rad)
        motion_state, motion = self.motion_loop.step(
            self.state.motion, meas, ref.x2d_rad, ref.x2d_dot_rad_s
        )
        self.state = CascadeState(force_state, ref, motion_state)
        self._saturated = motion.u != motion.u_raw
        self._diag = _diagnostics(force, ref.x2d_rad, ref.x2d_dot_rad_s, motion)
        return motion.u

    def diagnostics(self) -> dict[str, float]:
        return dict(self._diag)

    def config_dict(self) -> dict[str, Any]:
        return {
            "type": type(self).__name__,
            "nominal": config_dict(self.motion_loop.nominal),
            "force_loop": self.force_loop.config_dict(),
            "reference_filter": self.reference_filter.config_dict(),
            "motion_loop": {"type": type(self.motion_loop).__name__, **self.motion_loop.config_dict()},
        }


class TrackingController:
    """Motion loop alone, tracking a given reference(t) → (x2d, ẋ2d): the paper's Set1."""

    diagnostic_names = DIAGNOSTIC_NAMES

    def __init__(self, reference: Reference, motion_loop: MotionLoop) -> None:
        self.reference, self.motion_loop = reference, motion_loop
        self.state: Any = None  #: the motion loop's state record
        self._diag = nan_diagnostics(DIAGNOSTIC_NAMES)

    def reset(self, meas: Measurement) -> None:
        self.state = self.motion_loop.initial_state()
        self._diag = nan_diagnostics(DIAGNOSTIC_NAMES)

    def update(self, meas: Measurement) -> float:
        if self.state is None:
            raise RuntimeError("TrackingController.update called before reset")
        x2d, x2d_dot = self.reference(meas.t_s)
        self.state, motion = self.motion_loop.step(self.state, meas, x2d, x2d_dot)
        self._diag = _diagnostics(None, x2d, x2d_dot, motion)
        return motion.u

    def diagnostics(self) -> dict[str, float]:
        return dict(self._diag)

    def config_dict(self) -> dict[str, Any]:
        return {
            "type": type(self).__name__,
            "reference": jsonable(self.reference),
            "nominal": config_dict(self.motion_loop.nominal),
            "motion_loop": {"type": type(self.motion_loop).__name__, **self.motion_loop.config_dict()},
        }


# Named variants: (class, fields fixed by the name). An override may not change a fixed field.
HIGH_LEVEL: dict[str, dict[str, float]] = {
    "fdrc": {"gamma_theta1_per_rad2_s2": 0.0, "gamma_theta2_per_s2": 0.0},
    "farc": {},
}
LOW_LEVEL: dict[str, tuple[type, dict[str, float]]] = {
    "c1": (PIDFeedforwardLoop, {}),
    "c2": (ARCMotionLoop, {"gamma2_per_s2": 0.0}),
    "c3": (ARCMotionLoop, {}),
}


def make_controller(
    high: str | None,
    low: str,
    hyd: HydraulicParams,
    *,
    reference: Reference | None = None,
    **overrides: Any,
) -> CascadeController | TrackingController:
    """Build a paper controller by name.

    Args:
        high: "fdrc" or "farc" for a :class:`CascadeController`; None for a
            :class:`TrackingController` (Set1), which then needs ``reference``.
        low: "c1", "c2" or "c3".
        hyd: the plant's geometry and valve, copied into the :class:`NominalModel`.
        reference: t → (x2d, ẋ2d), only with ``high=None``.
        **overrides: any field of NominalModel, ForceLoop, ReferenceFilter or the motion loop
            by name; ``sample_time_s`` goes to every component.

    Raises:
        ValueError: unknown name or override (the message lists the valid ones), or an override
            of a field the name fixes (e.g. a non-zero Γ1 with "fdrc").
    """
    if high is not None and high not in HIGH_LEVEL:
        raise ValueError(f"unknown high-level controller {high!r}; valid: {sorted(HIGH_LEVEL)} or None")
    if low not in LOW_LEVEL:
        raise ValueError(f"unknown low-level controller {low!r}; valid: {sorted(LOW_LEVEL)}")
    if (high is None) != (reference is not None):
        raise ValueError("pass reference=... exactly when high is None (tracking only, Set1)")
    motion_cls, low_fixed = LOW_LEVEL[low]
    parts: dict[str, tuple[type, dict[str, float]]] = {"motion": (motion_cls, low_fixed)}
    if high is not None:
        parts["force"] = (ForceLoop, HIGH_LEVEL[high])
        parts["filter"] = (ReferenceFilter, {})
    accepted = {name: set(_init_fields(cls)) - {"nominal"} for name, (cls, _) in parts.items()}
    valid = set(_init_fields(NominalModel)).union(*accepted.values())
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for ({high}, {low}); valid: {sorted(valid)}")
    for _, fixed in parts.values():
        clash = sorted(set(fixed) & set(overrides))
        if clash:
            raise ValueError(f"{clash} fixed by the controller name ({high}, {low}); choose another name")

    nominal = NominalModel.from_hydraulics(
        hyd, **{k: v for k, v in overrides.items() if k in _init_fields(NominalModel)}
    )
    built = {}
    for name, (cls, fixed) in parts.items():
        kwargs = {k: v for k, v in overrides.items() if k in accepted[name]}
        if cls is not ReferenceFilter:
            kwargs["nominal"] = nominal
        built[name] = cls(**kwargs, **fixed)
    if high is None:
        return TrackingController(reference, built["motion"])
    return CascadeController(built["force"], built["filter"], built["motion"])


def _init_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.init)
