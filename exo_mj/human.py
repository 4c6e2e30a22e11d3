"""Human intent trajectories q_h(t) [rad] with analytic velocities [rad/s].

The human moves the shank by pulling and pressing the force sensor by hand (paper,
"Comparative experiment"); Figs. 6 and 9 show joint speeds up to a few tenths of a rad/s.
Each motion is deterministic given its parameters (and its seed, for the random one) and
evaluates vectorised: ``q, qdot = motion(t_s_array)``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from .params import ParameterError


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ParameterError(msg)


@dataclass(frozen=True)
class Hold:
    """The human holds still at ``q_rad`` (open-loop replays, detached experiments)."""

    q_rad: float = 0.0

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        return np.full_like(t, self.q_rad), np.zeros_like(t)

    def describe(self) -> dict:
        return {"kind": "hold", **asdict(self)}


@dataclass(frozen=True)
class PointToPoint:
    """Rest-to-rest moves through ``waypoints_rad`` with a trapezoidal velocity profile.

    Each move accelerates at ``a_max``, cruises at ``v_max`` (if the distance allows; else a
    triangular profile) and decelerates; the motion dwells ``dwell_s`` at every waypoint and
    repeats the waypoint cycle.  The paper's Set1 reference: v_max = 0.1 rad/s,
    a_max = 0.3 rad/s².
    """

    waypoints_rad: tuple[float, ...] = (0.0, 0.5)
    v_max_rad_s: float = 0.1
    a_max_rad_s2: float = 0.3
    dwell_s: float = 1.0

    def __post_init__(self) -> None:
        _require(len(self.waypoints_rad) >= 2, "PointToPoint needs at least two waypoints")
        _require(self.v_max_rad_s > 0 and self.a_max_rad_s2 > 0, "PointToPoint v_max and a_max must be > 0")
        _require(self.dwell_s >= 0, "PointToPoint dwell_s must be >= 0")

    def _segments(self) -> list[tuple[float, float, float, float, float]]:
        """(start q, signed distance, accel time, cruise time, move time) per move of one cycle."""
        w = list(self.waypoints_rad) + [self.waypoints_rad[0]]
        segs = []
        for a, b in zip(w[:-1], w[1:]):
            d = b - a
            dist = abs(d)
            ta = self.v_max_rad_s / self.a_max_rad_s2
            if self.a_max_rad_s2 * ta * ta >= dist:  # triangular
                ta = math.sqrt(dist / self.a_max_rad_s2)
                tc = 0.0
            else:
                tc = (dist - self.a_max_rad_s2 * ta * ta) / self.v_max_rad_s
            segs.append((a, d, ta, tc, 2 * ta + tc))
        return segs

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        segs = self._segments()
        period = sum(s[4] + self.dwell_s for s in segs)
        tau = np.mod(t, period)
        q = np.empty_like(t)
        v = np.empty_like(t)
        t0 = 0.0
        for q0, d, ta, tc, tm in segs:
            sgn = math.copysign(1.0, d) if d != 0 else 0.0
            a = self.a_max_rad_s2
            vpk = a * ta
            s = tau - t0
            # dwell first, then the move
            m = (s >= 0) & (s < self.dwell_s + tm)
            r = s[m] - self.dwell_s
            pos = np.where(
                r <= 0,
                0.0,
                np.where(
                    r < ta,
                    0.5 * a * r**2,
                    np.where(
                        r < ta + tc,
                        0.5 * a * ta**2 + vpk * (r - ta),
                        abs(d) - 0.5 * a * np.clip(tm - r, 0, None) ** 2,
                    ),
                ),
            )
            vel = np.where(
                r <= 0, 0.0, np.where(r < ta, a * r, np.where(r < ta + tc, vpk, a * np.clip(tm - r, 0, None)))
            )
            q[m] = q0 + sgn * pos
            v[m] = sgn * vel
            t0 += self.dwell_s + tm
        return q, v

    def describe(self) -> dict:
        return {"kind": "point_to_point", **asdict(self)}


@dataclass(frozen=True)
class SumOfSines:
    """q_h = offset + Σ A_i·sin(2π f_i t + φ_i), shifted so q_h(0) = offset (phases default 0)."""

    amplitudes_rad: tuple[float, ...] = (0.25, 0.1)
    frequencies_hz: tuple[float, ...] = (0.15, 0.4)
    phases_rad: tuple[float, ...] = (0.0, 0.0)
    offset_rad: float = 0.4

    def __post_init__(self) -> None:
        n = len(self.amplitudes_rad)
        _require(
            n == len(self.frequencies_hz) == len(self.phases_rad) and n > 0,
            "SumOfSines needs equally many amplitudes, frequencies and phases",
        )
        _require(all(f > 0 for f in self.frequencies_hz), "SumOfSines frequencies must be > 0 Hz")

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        q = np.full_like(t, self.offset_rad)
        v = np.zeros_like(t)
        for a, f, p in zip(self.amplitudes_rad, self.frequencies_hz, self.phases_rad):
            w = 2 * math.pi * f
            q += a * (np.sin(w * t + p) - math.sin(p))
            v += a * w * np.cos(w * t + p)
        return q, v

    def describe(self) -> dict:
        return {"kind": "sum_of_sines", **asdict(self)}


#: Window over which SmoothRandom is scaled [s] (the Table 1 run length).
SCALING_WINDOW_S = 40.0


@dataclass(frozen=True)
class SmoothRandom:
    """Band-limited random motion, like a person moving the shank by hand.

    Knots every 1/(2·bandwidth_hz) seconds are drawn uniformly in ``center ± amplitude``; a
    C² cubic spline through them (zero slope at both ends, first knot at ``center``) is scaled
    so that its rms speed over the first SCALING_WINDOW_S = 40 s equals ``rms_speed_rad_s``
    unless that would exceed ``max_amplitude_rad`` there, in which case the amplitude wins.
    Deterministic given ``seed``, and independent of ``duration_s`` over the first 40 s: a
    short run sees exactly the start of a long one.
    """

    seed: int = 0
    duration_s: float = 30.0
    rms_speed_rad_s: float = 0.15
    bandwidth_hz: float = 0.4
    center_rad: float = 0.4
    max_amplitude_rad: float = 0.55
    _spline: CubicSpline = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _require(self.duration_s > 0, f"SmoothRandom duration_s = {self.duration_s} must be > 0")
        _require(self.rms_speed_rad_s > 0, "SmoothRandom rms_speed_rad_s must be > 0")
        _require(0 < self.bandwidth_hz <= 5, "SmoothRandom bandwidth_hz must be in (0, 5]")
        _require(self.max_amplitude_rad > 0, "SmoothRandom max_amplitude_rad must be > 0")
        rng = np.random.default_rng(self.seed)
        dt_k = 0.5 / self.bandwidth_hz
        # Knots over at least the scaling window, so that a shorter run is the exact prefix
        # of a longer one with the same seed (the scale never depends on duration_s).
        horizon = max(self.duration_s, SCALING_WINDOW_S)
        n = int(math.ceil(horizon / dt_k)) + 2
        tk = np.arange(n) * dt_k
        yk = rng.uniform(-1.0, 1.0, n)
        yk[0] = 0.0
        unit = CubicSpline(tk, yk, bc_type="clamped")
        tt = np.linspace(0.0, SCALING_WINDOW_S, 4001)
        rms_v = float(np.sqrt(np.mean(unit(tt, 1) ** 2)))
        peak = float(np.max(np.abs(unit(tt))))
        scale = min(self.rms_speed_rad_s / rms_v, self.max_amplitude_rad / peak)
        object.__setattr__(self, "_spline", CubicSpline(tk, self.center_rad + scale * yk, bc_type="clamped"))

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=float)
        return self._spline(t), self._spline(t, 1)

    def describe(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        return {"kind": "smooth_random", **d}


MOTIONS = {"hold": Hold, "point_to_point": PointToPoint, "sum_of_sines": SumOfSines, "smooth_random": SmoothRandom}


def make_motion(kind: str, **params) -> Hold | PointToPoint | SumOfSines | SmoothRandom:
    """Build a motion by name; an unknown name lists the valid ones."""
    try:
        cls = MOTIONS[kind]
    except KeyError:
        raise ParameterError(f"unknown human motion {kind!r}; valid: {sorted(MOTIONS)}") from None
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})


# --------------------------------------------------------------------------- the human's limb
#: The two human models: ``motion`` (the limb is an ideal motion source on the intent) and
#: ``impedance`` (the limb has inertia and a muscle pulls it toward the intent).
HUMAN_MODELS = ("motion", "impedance")
#: Armature that turns the limb into a motion source [kg·m²]: the HMI spring's reaction
#: (≲ 1 N·m) decelerates it by < 1e-6 rad/s², so between samples it moves at the commanded
#: velocity and at the samples it sits on the intent.
MOTION_SOURCE_ARMATURE_KGM2 = 1e6
#: Actuator of the human's muscle on joint ``human_knee`` in the MJCF.
MUSCLE_ACTUATOR = "human_muscle"


@dataclass(frozen=True)
class HumanImpedance:
    """The impedance human, as the compiled model holds it.

    The limb (inertia ``inertia_kgm2`` = the armature of ``human_knee``) is pulled toward the
    intent q_h(t) by the muscle, an integrated-velocity servo (MJCF ``<intvelocity>``) whose
    activation is the muscle's set point r::

        J_h·θ̈_h = K_h·(r − θ_h) − B_h·θ̇_h + K·(q − θ_h),      ṙ = ctrl

    With r = q_h + (B_h/K_h)·q̇_h and ctrl = q̇_h this is K_h·(q_h − θ_h) + B_h·(q̇_h − θ̇_h):
    stiffness and damping about the intent.  The plant sets r and ctrl at every sample from
    the sampled intent (q̇_h constant over the sample), so r moves on continuously between
    samples, as the motion source does.  The limb's own weight is carried by the human
    (gravity compensation on body ``human_limb``): the intent is the posture the person holds.

    Attributes:
        inertia_kgm2: J_h, the limb's inertia about the knee axis [kg·m²].
        stiffness_nm_rad: K_h, the muscle's ``kp`` [N·m/rad].
        damping_nms_rad: B_h, the muscle's ``kv`` [N·m·s/rad].
        actuator: actuator id of the muscle.
        act_adr: its activation address (the set point r [rad]).
    """

    inertia_kgm2: float
    stiffness_nm_rad: float
    damping_nms_rad: float
    actuator: int
    act_adr: int

    @property
    def lead_s(self) -> float:
        """B_h/K_h [s]: the set point's lead on the intent that turns ``kv`` into damping about q̇_h."""
        return self.damping_nms_rad / self.stiffness_nm_rad

    @property
    def natural_frequency_rad_s(self) -> float:
        """√(K_h/J_h) [rad/s], the limb on its muscle with the interface detached."""
        return math.sqrt(self.stiffness_nm_rad / self.inertia_kgm2)

    def describe(self) -> dict:
        return {
            "inertia_kgm2": self.inertia_kgm2,
            "stiffness_nm_rad": self.stiffness_nm_rad,
            "damping_nms_rad": self.damping_nms_rad,
            "natural_frequency_rad_s": self.natural_frequency_rad_s,
            "damping_ratio": self.damping_nms_rad / (2.0 * math.sqrt(self.stiffness_nm_rad * self.inertia_kgm2)),
        }


def check_human_model(kind: str) -> str:
    """``kind`` if it is one of HUMAN_MODELS, else a ParameterError naming the valid ones."""
    if kind not in HUMAN_MODELS:
        raise ParameterError(f"unknown human model {kind!r}; valid: {', '.join(HUMAN_MODELS)}")
    return kind


def apply_human_model(spec, kind: str) -> dict:
    """Edit an MjSpec (before compiling) for the human model ``kind``; returns the edits to record.

    ``motion``: the limb's armature becomes MOTION_SOURCE_ARMATURE_KGM2 and the muscle (if the
    model has one) is switched off (kp = kv = 0), so the model is the motion source it was
    before the muscle existed, bit for bit.  ``impedance``: the model's own limb armature,
    muscle and gravity compensation of the limb; the model must have the muscle.
    """
    check_human_model(kind)
    joint = spec.joint("human_knee")
    muscle = spec.actuator(MUSCLE_ACTUATOR)
    if joint is None:  # load_model's validation names what is missing
        return {}
    if kind == "motion":
        joint.armature = MOTION_SOURCE_ARMATURE_KGM2
        if muscle is not None:
            gain, bias = list(muscle.gainprm), list(muscle.biasprm)
            gain[0] = 0.0
            bias[1] = bias[2] = 0.0
            muscle.gainprm, muscle.biasprm = gain, bias
        return {}
    if muscle is None:
        raise ParameterError(
            f"--human-model impedance needs an actuator named {MUSCLE_ACTUATOR!r} on joint human_knee "
            '(e.g. <intvelocity name="human_muscle" joint="human_knee" kp=… kv=… actrange=…>)'
        )
    body = spec.body("human_limb")
    if body is not None:
        body.gravcomp = 1.0
    return {"human_model": "impedance"}


def human_impedance(model, human_dof: int) -> HumanImpedance:
    """Read and check the impedance human of a compiled model (see :class:`HumanImpedance`)."""
    import mujoco

    a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, MUSCLE_ACTUATOR)
    if a < 0:
        raise ParameterError(f"the model has no actuator {MUSCLE_ACTUATOR!r} for the impedance human")
    kp = float(model.actuator_gainprm[a, 0])
    bias = model.actuator_biasprm[a]
    jnt = int(model.actuator_trnid[a, 0])
    ok = (
        model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        and int(model.jnt_dofadr[jnt]) == human_dof
        and model.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_INTEGRATOR
        and model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE
        and model.actuator_gear[a, 0] == 1.0
        and bias[0] == 0.0
        and bias[1] == -kp
    )
    if not ok:
        raise ParameterError(
            f"actuator {MUSCLE_ACTUATOR!r} must be <intvelocity joint='human_knee' kp=… kv=…> (gear 1), "
            "an integrated set point with stiffness kp and damping kv"
        )
    kv = -float(bias[2])
    inertia = float(model.dof_armature[human_dof])
    if not (kp > 0 and kv >= 0 and inertia > 0 and math.isfinite(kp + kv + inertia)):
        raise ParameterError(
            f"impedance human: kp = {kp:g} N*m/rad must be > 0, kv = {kv:g} N*m*s/rad >= 0 and the "
            f"human_knee armature {inertia:g} kg*m^2 > 0"
        )
    return HumanImpedance(inertia, kp, kv, int(a), int(model.actuator_actadr[a]))
