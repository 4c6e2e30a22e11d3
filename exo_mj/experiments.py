"""The paper's test sets Set1–Set4 and the rows of its Table 1, as data.

Set1  low-level tracking only: the paper's point-to-point reference (v_max 0.1 rad/s,
      a_max 0.3 rad/s²), human detached (interface stiffness 0).
Set2  FDRC or FARC with C1; the human moves the shank.
Set3  FARC with C1, C2 or C3.
Set4  Set3 with the 1.72 kg payload mounted on the shank.

The human intent in Set2–Set4 is a seeded smooth random motion (exo_mj.human.SmoothRandom),
the same for every row of a table with the same seed, so rows differ only by controller and
payload.  Speeds are like the paper's Figs. 6 and 9 (a few tenths of a rad/s).

Every rule that tells the sets apart lives here: :func:`configure` fills each set's defaults
and checks the choices, :func:`build_experiment` turns a configuration into plant,
controller and human intent, and :data:`SET1_ABSENT` names what a Set1 sweep may not vary.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .control import make_controller
from .control.cascade import HIGH_LEVEL, LOW_LEVEL
from .human import Hold, PointToPoint, SmoothRandom, SumOfSines, check_human_model
from .model import KneeExoModel, load_model, load_model_shared
from .params import MAX_DURATION_S, HydraulicParams, ParameterError, SensorParams

EXPERIMENTS = ("set1", "set2", "set3", "set4")
#: Names of the high-level force loops and the low-level motion loops, from the cascade's registry.
HIGH_LEVEL_NAMES: tuple[str, ...] = tuple(HIGH_LEVEL)
LOW_LEVEL_NAMES: tuple[str, ...] = tuple(LOW_LEVEL)

#: Set1 reference (paper): rest-to-rest 0 → 0.5 rad → 0 at v_max 0.1 rad/s, a_max 0.3 rad/s².
SET1_REFERENCE = PointToPoint(waypoints_rad=(0.0, 0.5), v_max_rad_s=0.1, a_max_rad_s2=0.3, dwell_s=1.0)
#: Payload of the paper's Set4 [kg].
SET4_PAYLOAD_KG = 1.72
DEFAULT_DURATION_S = {"set1": 25.0, "set2": 40.0, "set3": 40.0, "set4": 40.0}
_DEFAULTS = {  # experiment: (high, low, payload)
    "set1": (None, "c3", 0.0),
    "set2": ("farc", "c1", 0.0),
    "set3": ("farc", "c3", 0.0),
    "set4": ("farc", "c3", SET4_PAYLOAD_KG),
}
#: What Set1 does not have, by sweep parameter name, and why: a Set1 sweep may not vary these.
SET1_ABSENT: dict[str, str] = {
    "high": "set1 tests the low-level loop alone; it takes no high-level controller",
    "interface_stiffness_nm_rad": "set1 detaches the human (interface stiffness 0)",
    "human_seed": "set1 has no human motion; vary noise_seed instead",
}


def check_controller_names(high: str | None, low: str | None) -> None:
    """Raise ParameterError if ``high`` or ``low`` is not a controller name (None is not checked)."""
    if high is not None and high not in HIGH_LEVEL_NAMES:
        raise ParameterError(f"unknown high-level controller {high!r}; valid: {', '.join(HIGH_LEVEL_NAMES)}")
    if low is not None and low not in LOW_LEVEL_NAMES:
        raise ParameterError(f"unknown low-level controller {low!r}; valid: {', '.join(LOW_LEVEL_NAMES)}")


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that defines one run (recorded as ``config`` in result.json)."""

    experiment: str
    high: str | None
    low: str
    payload_kg: float | None  #: None = keep the model's payload mass
    duration_s: float
    seed: int
    human: dict = field(default_factory=dict)  #: human-motion description (kind + parameters)
    human_kind: str = "smooth_random"  #: one of HUMAN_MOTIONS (Set2–Set4)
    human_model: str = "motion"  #: one of HUMAN_MODELS: the limb as a motion source or with impedance

    def to_dict(self) -> dict:
        return asdict(self)


def configure(
    experiment: str,
    *,
    high: str | None = None,
    low: str | None = None,
    payload_kg: float | None = None,
    duration_s: float | None = None,
    seed: int = 0,
    human_kind: str = "smooth_random",
    human_model: str = "motion",
) -> ExperimentConfig:
    """Fill the paper's defaults for an experiment and check the choices.

    Payload: Set4 mounts 1.72 kg unless ``payload_kg`` says otherwise; the other sets keep
    the model's own payload mass unless ``payload_kg`` is given.  ``human_model``: one of
    HUMAN_MODELS (exo_mj.human.apply_human_model).
    """
    check_human_model(human_model)
    if experiment not in EXPERIMENTS:
        raise ParameterError(f"unknown experiment {experiment!r}; valid: {', '.join(EXPERIMENTS)}")
    d_high, d_low, d_payload = _DEFAULTS[experiment]
    if experiment == "set1" and high is not None:
        raise ParameterError("set1 tests the low-level loop alone; it takes no --high controller")
    high = d_high if high is None and experiment != "set1" else high
    low = d_low if low is None else low
    check_controller_names(high, low)
    if payload_kg is None and experiment == "set4":
        payload_kg = d_payload
    if payload_kg is not None and not payload_kg >= 0:
        raise ParameterError(f"payload {payload_kg!r} kg is invalid; it must be >= 0 kg")
    duration = DEFAULT_DURATION_S[experiment] if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
        raise ParameterError(f"duration {duration_s!r} s is invalid; it must be > 0 s and <= {MAX_DURATION_S:g} s")
    if experiment == "set1" and human_kind != "smooth_random":
        raise ParameterError("set1 detaches the human; it takes no --human motion")
    if human_kind not in HUMAN_MOTIONS:
        raise ParameterError(f"unknown human motion {human_kind!r}; valid: {', '.join(HUMAN_MOTIONS)}")
    if experiment == "set1":
        human = {
            "kind": "hold",
            "note": "human detached (interface stiffness 0)",
            "reference": SET1_REFERENCE.describe(),
        }
    else:
        human = human_motion(seed, duration, human_kind).describe()
    return ExperimentConfig(experiment, high, low, payload_kg, duration, int(seed), human, human_kind, human_model)


#: Human intents for Set2–Set4, all at the speeds of the paper's Figs. 6 and 9 (a few tenths
#: of a rad/s) around 0.4 rad.
HUMAN_MOTIONS = ("smooth_random", "sum_of_sines", "point_to_point")


@functools.lru_cache(maxsize=64, typed=True)  # typed: 1.0 and np.int64(1) are not the seed 1
def human_motion(seed: int, duration_s: float, kind: str = "smooth_random") -> SmoothRandom | SumOfSines | PointToPoint:
    """The human intent of Set2–Set4 (memoised: the motions are immutable, and building a
    smooth random one solves a spline, which a sweep of short runs would pay twice per run).

    * ``smooth_random`` (default): seeded band-limited motion, 0.15 rad/s rms, 0.4 Hz band,
      around 0.4 rad, peaks ≈ 0.4 rad/s — a person moving the shank by hand;
    * ``sum_of_sines``: 0.25 rad at 0.15 Hz plus 0.1 rad at 0.4 Hz, starting at rest at
      0.4 rad (peak 0.49 rad/s), deterministic;
    * ``point_to_point``: rest-to-rest 0.2 ↔ 0.6 rad at 0.3 rad/s, 0.6 rad/s², 1 s dwells.
    """
    if kind == "smooth_random":
        return SmoothRandom(seed=seed, duration_s=duration_s)
    if kind == "sum_of_sines":
        # Phases π/2: starts at rest (q̇_h(0) = 0) at the offset, then swings down.
        half_pi = math.pi / 2
        return SumOfSines(
            amplitudes_rad=(0.25, 0.1), frequencies_hz=(0.15, 0.4), phases_rad=(half_pi, half_pi), offset_rad=0.4
        )
    if kind == "point_to_point":
        return PointToPoint(waypoints_rad=(0.2, 0.6), v_max_rad_s=0.3, a_max_rad_s2=0.6, dwell_s=1.0)
    raise ParameterError(f"unknown human motion {kind!r}; valid: {', '.join(HUMAN_MOTIONS)}")


@dataclass(frozen=True)
class Table1Row:
    """One row of the paper's Table 1 with the paper's normalised interaction force."""

    key: str
    experiment: str
    high: str
    low: str
    payload_kg: float
    paper_nrms: float


#: Paper, Table 1 ("normalized average interaction force").
TABLE1 = (
    Table1Row("set2_fdrc_c1", "set2", "fdrc", "c1", 0.0, 0.1954),
    Table1Row("set2_farc_c1", "set2", "farc", "c1", 0.0, 0.1370),
    Table1Row("set3_farc_c2", "set3", "farc", "c2", 0.0, 0.1345),
    Table1Row("set3_farc_c3", "set3", "farc", "c3", 0.0, 0.1231),
    Table1Row("set4_farc_c1", "set4", "farc", "c1", SET4_PAYLOAD_KG, 0.1381),
    Table1Row("set4_farc_c2", "set4", "farc", "c2", SET4_PAYLOAD_KG, 0.1261),
    Table1Row("set4_farc_c3", "set4", "farc", "c3", SET4_PAYLOAD_KG, 0.1253),
)


def set1_reference(t_s: float) -> tuple[float, float]:
    """The paper's Set1 point-to-point reference (x2d [rad], ẋ2d [rad/s]) at one instant; before
    t = 0 (the settling pre-roll) it rests at its start."""
    q, v = SET1_REFERENCE(np.array([max(t_s, 0.0)]))
    return float(q[0]), float(v[0])


def build_experiment(
    cfg: ExperimentConfig,
    *,
    model_path: str | Path | None = None,
    sensors: SensorParams = SensorParams(),
    interface_stiffness_nm_rad: float | None = None,
    hyd_overrides: dict[str, float] | None = None,
    gains: dict[str, Any] | None = None,
    nominal_hyd: HydraulicParams | None = None,
    shared_model: bool = False,
) -> tuple[KneeExoModel, Any, Any]:
    """Plant, controller and human intent of one experiment configuration.

    Set1 detaches the human (interface stiffness 0) and tracks the paper's point-to-point
    reference; Set2–Set4 run the cascade against the seeded human motion of ``cfg.seed``,
    with the force loop's α1 limited to the knee's range (α1 beyond the end stops cannot be
    tracked).  ``nominal_hyd``: the geometry/valve the controller believes (default: the
    plant's own); ``gains``: controller overrides by field name (see
    exo_mj.control.make_controller); ``shared_model``: take the plant from
    :func:`exo_mj.model.load_model_shared` (sweeps).
    """
    set1 = cfg.experiment == "set1"
    km = (load_model_shared if shared_model else load_model)(
        model_path,
        payload_kg=cfg.payload_kg,
        hyd_overrides=hyd_overrides,
        interface_stiffness_nm_rad=0.0 if set1 else interface_stiffness_nm_rad,
        human_model=cfg.human_model,
    )
    hyd = km.hyd if nominal_hyd is None else nominal_hyd
    ts = sensors.sample_time_s
    if set1:
        controller = make_controller(None, cfg.low, hyd, reference=set1_reference, sample_time_s=ts, **(gains or {}))
        human = Hold(set1_reference(0.0)[0])
    else:
        lo, hi = km.q_range_rad
        controller = make_controller(
            cfg.high, cfg.low, hyd, sample_time_s=ts, **{"alpha1_min_rad": lo, "alpha1_max_rad": hi, **(gains or {})}
        )
        human = human_motion(cfg.seed, cfg.duration_s, cfg.human_kind)
    return km, controller, human
