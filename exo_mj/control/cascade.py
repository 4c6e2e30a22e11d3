"""The paper's cascade (force loop → reference filter → motion loop) and the Set1 tracker.

:func:`make_controller` builds the paper's combinations by name: high ∈ {"fdrc", "farc"}
(or None for Set1 tracking), low ∈ {"c1", "c2", "c3"}.  :data:`HIGH_LEVEL` and
:data:`LOW_LEVEL` are the one registry of those names; :func:`check_controller_names`
validates names against it for any caller.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import fields
from typing import Any, NamedTuple

import numpy as np

from exo_mj import jit
from exo_mj.control.base import config_dict, jsonable, nan_diagnostics
from exo_mj.control.force_loop import ForceLoop, ForceLoopOutput, ForceLoopState
from exo_mj.control.fused import (
    DIAGNOSTIC_NAMES,
    N_STATE,
    RESULT_U,
    S_MOTION,
    S_SATURATED,
    S_THETA1,
    S_THETA2,
    S_X1,
    S_X2D,
    S_X2D_DOT,
    cascade_arc_law,
    cascade_pid_law,
)
from exo_mj.control.motion_loops import (
    ARCMotionLoop,
    ARCState,
    MotionLoop,
    MotionOutput,
    PIDFeedforwardLoop,
    PIDState,
)
from exo_mj.control.nominal import NominalModel
from exo_mj.control.reference_filter import FilterState, ReferenceFilter
from exo_mj.measurement import Measurement
from exo_mj.params import HydraulicParams, ParameterError

__all__ = [  # cascade_*_law and DIAGNOSTIC_NAMES live in exo_mj.control.fused and are used from here too
    "DIAGNOSTIC_NAMES",
    "HIGH_LEVEL",
    "HIGH_LEVEL_NAMES",
    "LOW_LEVEL",
    "LOW_LEVEL_NAMES",
    "CascadeController",
    "CascadeState",
    "TrackingController",
    "cascade_arc_law",
    "cascade_pid_law",
    "check_controller_names",
    "make_controller",
]

Reference = Callable[[float], tuple[float, float]]  #: t [s] → (x2d [rad], ẋ2d [rad/s])


_NAN = math.nan


def _diagnostics(force: ForceLoopOutput | None, x2d: float, x2d_dot: float, motion: MotionOutput) -> dict[str, float]:
    """The DIAGNOSTIC_NAMES dict of one update (built directly: it runs every sample)."""
    if force is None:
        x1 = z1 = alpha1 = th1 = th2 = _NAN
    else:
        x1, z1, alpha1, th1, th2 = force
    return {
        "x1": x1,
        "z1": z1,
        "alpha1": alpha1,
        "x2d": x2d,
        "x2d_dot": x2d_dot,
        "z2": motion.z2_rad,
        "theta_hat_1": th1,
        "theta_hat_2": th2,
        "theta_hat_e": motion.theta_hat_e,
        "u_raw": motion.u_raw,
        "u": motion.u,
    }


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

    Two ways to run the same composition, with bit-identical results
    (tests/test_control_native.py):

    * generic: calls the components' ``step`` methods; any :class:`MotionLoop` works;
    * fused (default when the components are the built-in ForceLoop, ReferenceFilter and
      ARCMotionLoop or PIDFeedforwardLoop): one call per sample of :func:`cascade_arc_law` or
      :func:`cascade_pid_law`, the same laws composed on floats, compiled by numba when it is
      installed (``native=None``; True requires it, False runs the Python functions).  The
      state then lives in a float vector, and ``state`` builds the :class:`CascadeState` from it
      when asked.  The fused path exists for speed: the Python call layers of the generic path
      cost about as much per sample as the plant's hydraulics over the physics steps of a sample.
    """

    diagnostic_names = DIAGNOSTIC_NAMES

    def __init__(
        self,
        force_loop: ForceLoop,
        reference_filter: ReferenceFilter,
        motion_loop: MotionLoop,
        *,
        fused: bool = True,
        native: bool | None = None,
    ) -> None:
        _check_path_args(fused, native)
        ts = {force_loop.sample_time_s, reference_filter.sample_time_s, motion_loop.sample_time_s}
        if len(ts) != 1:
            raise ParameterError(f"CascadeController: components disagree on sample_time_s: {ts}")
        if force_loop.nominal != motion_loop.nominal:
            raise ParameterError("CascadeController: force and motion loops need the same NominalModel")
        self.force_loop, self.reference_filter, self.motion_loop = (
            force_loop,
            reference_filter,
            motion_loop,
        )
        self._state: CascadeState | None = None
        self._saturated = False
        self._diag = nan_diagnostics(DIAGNOSTIC_NAMES)
        self._fused = _FusedCascade.build(force_loop, reference_filter, motion_loop, native) if fused else None

    @property
    def update_path(self) -> str:
        """How updates run: "generic", "fused (python)" or "fused (native)"."""
        if self._fused is None:
            return "generic"
        return f"fused ({'native' if self._fused.native else 'python'})"

    @property
    def state(self) -> CascadeState | None:
        """All changing state after the last update (None before reset)."""
        if self._fused is not None:
            return self._fused.state()
        return self._state

    @property
    def saturated(self) -> bool:
        """Whether the last command was clipped to the valve limit (the force loop then holds β̂
        for the next sample: the anti-windup)."""
        if self._fused is not None:
            return self._fused.saturated()
        return self._saturated

    def reset(self, meas: Measurement) -> None:
        """x1 = 0, β̂ = β̂(0) (see ForceLoop), filter at rest at the measured q, θ̂e = 0."""
        meas = Measurement._make(map(float, meas))  # float64, as in update
        self._saturated = False
        self._state = CascadeState(
            self.force_loop.initial_state(meas.q_rad, meas.f_hm_nm),
            self.reference_filter.initial_state(meas.q_rad),
            self.motion_loop.initial_state(),
        )
        self._diag = nan_diagnostics(DIAGNOSTIC_NAMES)
        if self._fused is not None:
            self._fused.reset(self._state)

    def update(self, meas: Measurement) -> float:
        if self._fused is not None:
            return self._fused.update(meas)
        if self._state is None:
            raise RuntimeError("CascadeController.update called before reset")
        meas = Measurement._make(map(float, meas))  # float64 arithmetic for any numeric input
        # Anti-windup: hold β̂ while the previous command saturated.
        force_state, force = self.force_loop.step(self._state.force, meas.t_s, meas.f_hm_nm, adapt=not self._saturated)
        ref = self.reference_filter.step(self._state.filter, force.alpha1_rad)
        motion_state, motion = self.motion_loop.step(self._state.motion, meas, ref.x2d_rad, ref.x2d_dot_rad_s)
        self._state = CascadeState(force_state, ref, motion_state)
        self._saturated = motion.u != motion.u_raw
        self._diag = _diagnostics(force, ref.x2d_rad, ref.x2d_dot_rad_s, motion)
        return motion.u

    def diagnostics(self) -> dict[str, float]:
        if self._fused is not None:
            return self._fused.diagnostics()
        return dict(self._diag)

    def config_dict(self) -> dict[str, Any]:
        return {
            "type": type(self).__name__,
            "update_path": self.update_path,  # provenance; all paths give the same commands
            "nominal": config_dict(self.motion_loop.nominal),
            "force_loop": self.force_loop.config_dict(),
            "reference_filter": self.reference_filter.config_dict(),
            "motion_loop": {"type": type(self.motion_loop).__name__, **self.motion_loop.config_dict()},
        }


class _FusedCascade:
    """State vector, parameter vectors and the fused law of one CascadeController."""

    def __init__(self, force_loop: ForceLoop, motion_loop: Any, arc: bool, native: bool, law: Callable, params):
        self.force_loop, self.arc, self.native, self.law, self.params = force_loop, arc, native, law, params
        self.motion_state = ARCState if arc else PIDState
        self.s: Any = None
        self.values: tuple[float, ...] | None = None

    @classmethod
    def build(cls, force_loop, reference_filter, motion_loop, native: bool | None) -> _FusedCascade | None:
        """The fused path for built-in components (exact types: a subclass may change ``step``), else None."""
        if type(force_loop) is not ForceLoop or type(reference_filter) is not ReferenceFilter:
            return None
        if type(motion_loop) not in (ARCMotionLoop, PIDFeedforwardLoop):
            return None
        arc = type(motion_loop) is ARCMotionLoop
        if native is None:
            native = jit.native_usable()
        params = [force_loop.law_params, reference_filter.law_params, motion_loop.law_params]
        if arc:
            params.append(motion_loop.nominal.vector)
        if native:
            try:
                from exo_mj.control import native as compiled
            except Exception as exc:  # asked for explicitly: say what is missing
                raise ImportError(
                    f"the native controller path needs a working numba: pip install 'exo-mj[fast]' ({exc})"
                ) from exc
            law = compiled.compiled_law(arc)  # compiled or loaded now, not in a run's first update
            params = [np.array(p, dtype=np.float64) for p in params]
        else:
            law = cascade_arc_law if arc else cascade_pid_law
        return cls(force_loop, motion_loop, arc, native, law, tuple(params))

    def reset(self, state: CascadeState) -> None:
        f, r, m = state
        s = [0.0] * N_STATE
        s[S_X1], (s[S_THETA1], s[S_THETA2]) = f.x1_nm_s, f.theta_hat
        s[S_X2D], s[S_X2D_DOT], s[S_MOTION], s[S_SATURATED] = r.x2d_rad, r.x2d_dot_rad_s, m[0], 0.0
        self.s = np.array(s, dtype=np.float64) if self.native else s
        self.values = None

    def update(self, meas: Measurement) -> float:
        if self.s is None:
            raise RuntimeError("CascadeController.update called before reset")
        # float(): one argument type for the compiled law whatever the caller passes (ints,
        # numpy scalars), and the float64 arithmetic of the generic path, which coerces too.
        t, q, qdot, f, p1, p2 = map(float, meas)
        x1d, x1d_dot = map(float, self.force_loop.x1d(t))
        if self.arc:
            v = self.law(self.s, f, q, p1, p2, x1d, x1d_dot, *self.params)
        else:
            v = self.law(self.s, f, q, qdot, x1d, x1d_dot, *self.params)
        self.values = v
        return v[RESULT_U]

    def diagnostics(self) -> dict[str, float]:
        if self.values is None:
            return nan_diagnostics(DIAGNOSTIC_NAMES)
        return dict(zip(DIAGNOSTIC_NAMES, self.values))

    def saturated(self) -> bool:
        return self.s is not None and self.s[S_SATURATED] != 0.0

    def state(self) -> CascadeState | None:
        if self.s is None:
            return None
        s = self.s.tolist() if self.native else self.s
        return CascadeState(
            ForceLoopState(s[S_X1], (s[S_THETA1], s[S_THETA2])),
            FilterState(s[S_X2D], s[S_X2D_DOT]),
            self.motion_state(s[S_MOTION]),
        )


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


# The registry of controller names: (class, fields fixed by the name). An override may not
# change a fixed field.
HIGH_LEVEL: dict[str, dict[str, float]] = {
    "fdrc": {"gamma_theta1_per_rad2_s2": 0.0, "gamma_theta2_per_s2": 0.0},
    "farc": {},
}
LOW_LEVEL: dict[str, tuple[type, dict[str, float]]] = {
    "c1": (PIDFeedforwardLoop, {}),
    "c2": (ARCMotionLoop, {"gamma2_per_s2": 0.0}),
    "c3": (ARCMotionLoop, {}),
}
HIGH_LEVEL_NAMES: tuple[str, ...] = tuple(HIGH_LEVEL)  #: ("fdrc", "farc")
LOW_LEVEL_NAMES: tuple[str, ...] = tuple(LOW_LEVEL)  #: ("c1", "c2", "c3")


def check_controller_names(high: str | None, low: str) -> None:
    """Raise ParameterError (a ValueError) unless ``high`` names a high-level loop of the
    registry or is None (Set1 tracking only), and ``low`` names a low-level loop; the message
    lists the valid names."""
    if high is not None and high not in HIGH_LEVEL:
        valid = ", ".join(map(repr, sorted(HIGH_LEVEL)))
        raise ParameterError(f"unknown high-level controller {high!r}; valid: {valid} (or None for tracking only)")
    if low not in LOW_LEVEL:
        valid = ", ".join(map(repr, sorted(LOW_LEVEL)))
        raise ParameterError(f"unknown low-level controller {low!r}; valid: {valid}")


def make_controller(
    high: str | None,
    low: str,
    hyd: HydraulicParams,
    *,
    reference: Reference | None = None,
    fused: bool = True,
    native: bool | None = None,
    **overrides: Any,
) -> CascadeController | TrackingController:
    """Build a paper controller by name.

    Args:
        high: "fdrc" or "farc" for a :class:`CascadeController`; None for a
            :class:`TrackingController` (Set1), which then needs ``reference``.
        low: "c1", "c2" or "c3".
        hyd: the plant's geometry and valve, copied into the :class:`NominalModel`.
        reference: t → (x2d, ẋ2d), only with ``high=None``.
        fused, native: how a :class:`CascadeController` runs (see there); results are the same.
        **overrides: any field of NominalModel, ForceLoop, ReferenceFilter or the motion loop
            by name; ``sample_time_s`` goes to every component.

    Raises:
        ValueError: unknown name or override (the message lists the valid ones), or an override
            of a field the name fixes (e.g. a non-zero Γ1 with "fdrc").
    """
    _check_path_args(fused, native)
    check_controller_names(high, low)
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
    return CascadeController(built["force"], built["filter"], built["motion"], fused=fused, native=native)


def _check_path_args(fused: Any, native: Any) -> None:
    if not isinstance(fused, bool) or not (native is None or isinstance(native, bool)):
        raise ValueError(
            f"fused = {fused!r} must be True or False and native = {native!r} True, False or None: "
            "they choose how the cascade runs and are not controller gains"
        )


def _init_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.init)
