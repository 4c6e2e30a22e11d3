"""Load and validate the knee-exoskeleton MJCF into a compiled model plus parameter records.

Every name the code touches is looked up here, once; a missing name fails with a message that
lists what the model does have.  The plant's constants (mechanics in MJCF elements, hydraulics
in ``<custom><numeric>``) live in the model file; payload and interface-stiffness edits go
through :class:`mujoco.MjSpec`, exactly as editing the XML by hand would.

This module also chooses the hydraulic plugin (:func:`make_plugin`): it is the one place that
knows both the readable Python plugin of :mod:`exo_mj.hydraulics` and the native one of
:mod:`exo_mj.fastpath`, so neither of those imports the other's chooser.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from . import jit
from .human import HumanImpedance, apply_human_model, human_impedance
from .hydraulics import HydraulicPlugin, PluginIds, loading_models
from .params import HYD_NUMERIC_FIELDS, MAX_PAYLOAD_KG, HydraulicParams, ParameterError
from .rig import DATASHEET_NUMERIC_FIELDS, DERIVED_NUMERICS, ValveDatasheet, oil_column_mode, valve_figures

DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "data" / "knee_exo.xml"

BODY_NAMES = ("thigh", "shank", "payload", "human_limb")
SITE_NAMES = ("cyl_base", "cyl_rod")
SENSOR_NAMES = ("knee_q", "knee_qdot", "human_q", "hmi_deflection", "cylinder_torque")
_ALLOWED_INTEGRATORS = (mujoco.mjtIntegrator.mjINT_EULER, mujoco.mjtIntegrator.mjINT_IMPLICITFAST)


class ModelError(ValueError):
    """The MJCF is missing, malformed or incomplete for this simulator."""


@dataclass(frozen=True)
class MechanicalSummary:
    """Effective SI mechanics of the compiled knee (what is actually simulated)."""

    J_kgm2: float  #: inertia about the knee incl. armature and payload, at q = 0 [kg·m²]
    gravity_nm: float  #: m·g·l_c of shank + payload [N·m]
    damping_nms: float  #: viscous joint damping B [N·m·s/rad]
    coulomb_nm: float  #: Coulomb amplitude A [N·m]
    interface_stiffness_nm_rad: float  #: K of the HMI tendon [N·m/rad]
    payload_kg: float  #: payload body mass [kg]


@dataclass(frozen=True)
class KneeExoModel:
    """A compiled, validated knee-exoskeleton model and everything looked up from it."""

    model: mujoco.MjModel
    hyd: HydraulicParams
    mech: MechanicalSummary
    plugin_ids: PluginIds
    path: Path
    sha256: str
    human_qpos: int
    human_dof: int
    key_home: int
    body_ids: tuple[int, ...]
    site_ids: tuple[int, ...]
    sensor_adr: dict[str, int]
    edits: dict[str, Any]
    #: the valve as its data sheet gives it, when the model describes it so (``valve_*`` numerics)
    valve_sheet: ValveDatasheet | None = None
    #: the impedance human's limb and muscle; None = the human is a motion source
    human: HumanImpedance | None = None

    @property
    def knee_qpos(self) -> int:
        """qpos index of the knee (the plugin's, looked up once)."""
        return self.plugin_ids.qpos_adr

    @property
    def knee_dof(self) -> int:
        """dof index of the knee."""
        return self.plugin_ids.dof_adr

    @property
    def q_range_rad(self) -> tuple[float, float]:
        """Knee joint range (end stops) [rad]."""
        lo, hi = self.model.jnt_range[self.model.dof_jntid[self.knee_dof]]
        return float(lo), float(hi)

    @property
    def dt_s(self) -> float:
        return float(self.model.opt.timestep)

    @functools.cached_property
    def _scratch(self) -> tuple[threading.Lock, mujoco.MjData]:
        return threading.Lock(), mujoco.MjData(self.model)

    @contextlib.contextmanager
    def borrow_data(self) -> Iterator[mujoco.MjData]:
        """An MjData for one run: the model's reusable one, or a new one if another run holds it.

        Building an MjData in the Python bindings costs as much as a few ticks of the closed
        loop, while ``mj_resetDataKeyframe``, which every run starts with, restores all of it in
        microseconds; runs are therefore bit-identical whether or not the data is reused
        (tests/test_closed_loop.py).  :func:`exo_mj.sim.simulate` borrows it.
        Runs may overlap in one process (a hydraulic plugin is bound per MjData): the lock gives
        a second run that starts while the first holds the reusable data an MjData of its own.
        """
        lock, data = self._scratch
        if not lock.acquire(blocking=False):
            yield mujoco.MjData(self.model)
            return
        try:
            yield data
        finally:
            lock.release()

    def plugin(self, data: mujoco.MjData, fast: bool | None = None) -> HydraulicPlugin:
        """The hydraulic actuator plugin bound to ``data`` (a context manager).

        ``fast=None``: the native numba plugin if the ``fast`` extra is installed, else the
        Python one; both give the same results (tests/test_fastpath.py).
        """
        return make_plugin(self.model, data, self.hyd, self.plugin_ids, fast=fast)

    def plant_dict(self) -> dict[str, Any]:
        """The ``"plant"`` block of result.json: effective SI parameters actually simulated."""
        out: dict[str, Any] = {
            "J_kgm2": self.mech.J_kgm2,
            "gravity_nm": self.mech.gravity_nm,
            "damping_nms": self.mech.damping_nms,
            "coulomb_nm": self.mech.coulomb_nm,
            "interface_stiffness": {"value": self.mech.interface_stiffness_nm_rad, "unit": "N*m/rad"},
            "payload_kg": self.mech.payload_kg,
            "timestep_s": self.dt_s,
        }
        out.update(self.hyd.as_numeric_dict())
        sheet = self.valve_sheet
        if sheet is not None:
            out.update({key: float(getattr(sheet, field)) for key, field in DATASHEET_NUMERIC_FIELDS.items()})
        out.update(valve_figures(self.hyd, None if sheet is None else sheet.rated_dp_pa))
        mode = oil_column_mode(self.hyd, self.mech.J_kgm2, self.mech.gravity_nm, self.mech.damping_nms, 0.0)
        out["oil_column_rad_s"] = mode.frequency_rad_s
        out["oil_column_damping_ratio"] = mode.damping_ratio
        out["human"] = {"model": "motion"} if self.human is None else {"model": "impedance", **self.human.describe()}
        return out


def make_plugin(
    model: mujoco.MjModel, data: mujoco.MjData, hp: HydraulicParams, ids: PluginIds, fast: bool | None = None
) -> HydraulicPlugin:
    """The hydraulic plugin bound to ``data``: native (numba, :mod:`exo_mj.fastpath`) or Python.

    ``fast=None`` uses the native plugin when numba is installed and loads
    (:func:`exo_mj.jit.native_usable`), ``True`` requires it (an ImportError names the missing
    extra), ``False`` selects the readable Python plugin.  Both give the same results
    (tests/test_fastpath.py).
    """
    if fast is None:
        fast = jit.native_usable()
    if not fast:
        return HydraulicPlugin(model, data, hp, ids)
    if not jit.numba_available():
        raise ImportError("the native hydraulic plugin needs numba: pip install 'exo-mj[fast]'")
    from .fastpath import FastHydraulicPlugin

    return FastHydraulicPlugin(model, data, hp, ids)


def _names(model: mujoco.MjModel, objtype: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, objtype, i) or f"<unnamed {i}>" for i in range(count)]


def _lookup(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str, count: int, what: str) -> int:
    idx = mujoco.mj_name2id(model, objtype, name)
    if idx < 0:
        raise ModelError(f"model has no {what} named {name!r}; {what}s present: {_names(model, objtype, count)}")
    return idx


def _numeric(model: mujoco.MjModel, name: str) -> float:
    idx = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if idx < 0:
        raise ModelError(f"model lacks <numeric name={name!r}>; every one of {sorted(HYD_NUMERIC_FIELDS)} is required")
    data = model.numeric(idx).data
    if data.shape != (1,):
        raise ModelError(f"<numeric name={name!r}> must hold exactly one value, has {data.size}")
    return float(data[0])


def valve_datasheet_from_model(model: mujoco.MjModel) -> ValveDatasheet | None:
    """The valve data sheet of the model's ``valve_*`` numerics, or None if it has none.

    Required once any is given: rated flow and drop, internal leakage and its pressure, and
    bandwidth; ``valve_pilot_flow_m3_s`` defaults to 0 and ``valve_flow_ratio`` to 1.
    """
    present = {
        key for key in DATASHEET_NUMERIC_FIELDS if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, key) >= 0
    }
    if not present:
        return None
    optional = {"valve_pilot_flow_m3_s": 0.0, "valve_flow_ratio": 1.0}
    missing = sorted(set(DATASHEET_NUMERIC_FIELDS) - present - set(optional))
    if missing:
        raise ModelError(f"the valve data sheet (<numeric valve_*>) is incomplete: missing {missing}")
    values = {
        field: _numeric(model, key) if key in present else optional[key]
        for key, field in DATASHEET_NUMERIC_FIELDS.items()
    }
    try:
        return ValveDatasheet(**values)
    except ParameterError as exc:
        msg = str(exc)
        for key, field in DATASHEET_NUMERIC_FIELDS.items():
            msg = msg.replace(f"ValveDatasheet.{field}", f"<numeric {key}>")
        raise ModelError(msg) from None


def valve_sheet_in_spec(spec: mujoco.MjSpec) -> bool:
    """Whether the model describes its valve by a data sheet (any ``valve_*`` numeric)."""
    return any(spec.numeric(key) is not None for key in DATASHEET_NUMERIC_FIELDS)


def hydraulics_from_model(model: mujoco.MjModel, overridden: frozenset[str] = frozenset()) -> HydraulicParams:
    """Read and range-check every ``hyd_*``/``knee_*`` numeric of the model.

    A model that describes its valve by a data sheet (``valve_*``, see :mod:`exo_mj.rig`) gets
    the flow gains, null leakage and spool bandwidth derived from it and may not give them too,
    except those named in ``overridden`` (the ``hyd_overrides`` of :func:`load_model`: an
    explicit override of one coefficient replaces its derivation).
    """
    sheet = valve_datasheet_from_model(model)
    values = {}
    for key, field in HYD_NUMERIC_FIELDS.items():
        if sheet is not None and key in DERIVED_NUMERICS and key not in overridden:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, key) >= 0:
                raise ModelError(
                    f"<numeric {key}> is derived from the valve data sheet (valve_*) the model also gives; "
                    "give one of the two"
                )
            continue
        values[field] = _numeric(model, key)
    if sheet is not None:
        derived = {k: v for k, v in sheet.coefficients().items() if k not in overridden}
        values.update({HYD_NUMERIC_FIELDS[key]: value for key, value in derived.items()})
    try:
        return HydraulicParams(**values)
    except ParameterError as exc:
        # Name the MJCF element, not only the Python field.
        inv = {v: k for k, v in HYD_NUMERIC_FIELDS.items()}
        msg = str(exc)
        for field, key in inv.items():
            msg = msg.replace(f"HydraulicParams.{field}", f"<numeric {key}>")
        raise ModelError(msg) from None


def _compile(spec: mujoco.MjSpec, source: str) -> mujoco.MjModel:
    # MuJoCo calls the actuator callbacks while compiling, for scratch data no plugin is bound
    # to: not stray steps (plugins may be bound; hydraulics.loading_models).
    try:
        with loading_models():
            return spec.compile()
    except Exception as exc:  # mujoco raises ValueError with the compiler's message
        raise ModelError(f"MJCF {source} does not compile: {exc}") from None


def load_spec(path: str | Path | None = None) -> tuple[mujoco.MjSpec, Path, str]:
    """Parse an MJCF file into an editable spec; returns (spec, resolved path, sha256)."""
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    if not p.is_file():
        raise ModelError(f"model file not found: {p}")
    raw = p.read_bytes()
    try:
        spec = mujoco.MjSpec.from_file(str(p))
    except Exception as exc:
        raise ModelError(f"MJCF {p} is malformed: {exc}") from None
    return spec, p.resolve(), hashlib.sha256(raw).hexdigest()


def load_model(
    path: str | Path | None = None,
    *,
    payload_kg: float | None = None,
    interface_stiffness_nm_rad: float | None = None,
    hyd_overrides: dict[str, float] | None = None,
    human_model: str = "motion",
) -> KneeExoModel:
    """Load, optionally edit, compile and validate the knee-exoskeleton MJCF.

    Args:
        path: MJCF file; ``None`` = the embedded default model.
        payload_kg: if given, the mass of body ``payload`` (kg, ≥ 0), set through MjSpec —
            identical to editing ``<body name="payload"><inertial mass=…>`` in the file.
        interface_stiffness_nm_rad: if given, the stiffness of tendon ``hmi`` (0 detaches the human).
        hyd_overrides: ``{numeric name: value}`` replacing ``<numeric>`` data (e.g. for sweeps).
        human_model: ``"motion"`` or ``"impedance"`` (:func:`exo_mj.human.apply_human_model`).
    """
    spec, p, sha = load_spec(path)
    edits: dict[str, Any] = apply_human_model(spec, human_model)
    if payload_kg is not None:
        if not (isinstance(payload_kg, (int, float)) and 0.0 <= payload_kg <= MAX_PAYLOAD_KG):
            raise ParameterError(f"payload_kg = {payload_kg!r} is invalid; valid range is [0, {MAX_PAYLOAD_KG:g}] kg")
        body = spec.body("payload")
        if body is None:
            raise ModelError(f"model {p} has no body named 'payload' to carry the payload")
        body.mass = float(payload_kg)
        edits["payload_kg"] = float(payload_kg)
    if interface_stiffness_nm_rad is not None:
        k = float(interface_stiffness_nm_rad)
        if not (math.isfinite(k) and k >= 0.0):
            raise ParameterError(f"interface_stiffness_nm_rad = {k!r} must be finite and >= 0")
        tendon = spec.tendon("hmi")
        if tendon is None:
            raise ModelError(f"model {p} has no tendon named 'hmi'")
        stiff = np.array(tendon.stiffness, dtype=float)
        stiff[0] = k
        tendon.stiffness = stiff
        edits["interface_stiffness_nm_rad"] = k
    for name, value in (hyd_overrides or {}).items():
        if name not in HYD_NUMERIC_FIELDS and name not in DATASHEET_NUMERIC_FIELDS:
            raise ParameterError(
                f"unknown hydraulic parameter {name!r}; valid names: "
                f"{sorted(HYD_NUMERIC_FIELDS) + sorted(DATASHEET_NUMERIC_FIELDS)}"
            )
        num = spec.numeric(name)
        if num is None and name in DERIVED_NUMERICS and valve_sheet_in_spec(spec):
            num = spec.add_numeric(name=name)  # replaces the data sheet's derivation of this one
        if num is None:
            raise ModelError(f"model {p} lacks <numeric name={name!r}>")
        num.data = [float(value)]
        edits[name] = float(value)
    model = _compile(spec, str(p))
    with loading_models():  # validate runs mj_forward on scratch data
        return validate(model, p, sha, edits)


def load_model_shared(
    path: str | Path | None = None,
    *,
    payload_kg: float | None = None,
    interface_stiffness_nm_rad: float | None = None,
    hyd_overrides: dict[str, float] | None = None,
    human_model: str = "motion",
) -> KneeExoModel:
    """:func:`load_model`, memoised on the file's sha256 and the edits (the last 16 kept).

    For sweep workers, which load the same few models for run after run (parse, compile and
    validate cost milliseconds, more than a short run's setup should). The model is *shared*
    between callers: read it, never modify it.  An edited file has a new hash, so it is
    loaded afresh.
    """
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    try:
        sha = hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError:  # let load_model raise its clear error
        return load_model(
            path,
            payload_kg=payload_kg,
            interface_stiffness_nm_rad=interface_stiffness_nm_rad,
            hyd_overrides=hyd_overrides,
            human_model=human_model,
        )
    hyd = tuple(sorted((hyd_overrides or {}).items()))
    return _load_shared(str(p.resolve()), sha, payload_kg, interface_stiffness_nm_rad, hyd, human_model)


@functools.lru_cache(maxsize=16)
def _load_shared(path: str, sha: str, payload_kg, stiffness, hyd: tuple, human_model: str = "motion") -> KneeExoModel:
    km = load_model(
        path,
        payload_kg=payload_kg,
        interface_stiffness_nm_rad=stiffness,
        hyd_overrides=dict(hyd),
        human_model=human_model,
    )
    if km.sha256 != sha:  # the file changed between hashing and loading: do not cache it under `sha`
        raise ModelError(f"model file {path} changed while it was being loaded; try again")
    return km


def validate(model: mujoco.MjModel, path: Path, sha: str, edits: dict[str, Any]) -> KneeExoModel:
    """Check that a compiled model has everything the simulator needs; build the records."""
    obj = mujoco.mjtObj
    body_ids = tuple(_lookup(model, obj.mjOBJ_BODY, b, model.nbody, "body") for b in BODY_NAMES)
    site_ids = tuple(_lookup(model, obj.mjOBJ_SITE, s, model.nsite, "site") for s in SITE_NAMES)
    knee = _lookup(model, obj.mjOBJ_JOINT, "knee", model.njnt, "joint")
    human = _lookup(model, obj.mjOBJ_JOINT, "human_knee", model.njnt, "joint")
    hmi = _lookup(model, obj.mjOBJ_TENDON, "hmi", model.ntendon, "tendon")
    cyl = _lookup(model, obj.mjOBJ_ACTUATOR, "cylinder", model.nu, "actuator")
    fric = _lookup(model, obj.mjOBJ_ACTUATOR, "knee_friction", model.nu, "actuator")
    sensor_adr = {
        s: int(model.sensor_adr[_lookup(model, obj.mjOBJ_SENSOR, s, model.nsensor, "sensor")]) for s in SENSOR_NAMES
    }
    key = _lookup(model, obj.mjOBJ_KEY, "home", model.nkey, "keyframe")

    for j, name in ((knee, "knee"), (human, "human_knee")):
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ModelError(f"joint {name!r} must be a hinge")
    if model.actuator_dyntype[cyl] != mujoco.mjtDyn.mjDYN_USER or model.actuator_actnum[cyl] != 3:
        raise ModelError('actuator \'cylinder\' must have dyntype="user" actdim="3" (act = [P1, P2, x_v])')
    for a, name in ((cyl, "cylinder"), (fric, "knee_friction")):
        if model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_USER:
            raise ModelError(f'actuator {name!r} must have biastype="user"')
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or model.actuator_trnid[a, 0] != knee:
            raise ModelError(f"actuator {name!r} must act on joint 'knee'")
        if model.actuator_gear[a, 0] != 1.0:
            raise ModelError(f"actuator {name!r} must have gear 1 (the plugin returns knee torque in N*m)")
    if model.opt.integrator not in _ALLOWED_INTEGRATORS:
        raise ModelError(
            "option integrator must be Euler or implicitfast: the hydraulic plugin's act_dot relies on "
            f"MuJoCo's one-step activation update (got {mujoco.mjtIntegrator(model.opt.integrator).name})"
        )

    # f_hm is computed as K·(q_h − q): the interface must be a pure linear spring at zero length.
    if np.ravel(model.tendon_lengthspring[hmi])[:2].any() or np.ravel(model.tendon_damping)[hmi] != 0.0:
        raise ModelError(
            "tendon 'hmi' must be a pure spring with springlength 0 and damping 0 "
            "(the interaction torque is taken as K*(q_h - q))"
        )
    _check_hmi_coupling(model, knee, human, hmi)
    k_hmi = float(np.ravel(model.tendon_stiffness)[hmi])
    if not (math.isfinite(k_hmi) and k_hmi >= 0.0):  # the same range as --interface-stiffness edits
        raise ModelError(f"tendon 'hmi' stiffness = {k_hmi!r} N*m/rad is invalid; it must be finite and >= 0")
    hyd = hydraulics_from_model(model, frozenset(edits))
    lo, hi = (float(x) for x in model.jnt_range[knee])
    if not model.jnt_limited[knee]:
        raise ModelError("joint 'knee' must be limited (end stops) so chamber volumes stay positive")
    vlo, vhi = hyd.q_limits_for_positive_volume_rad()
    if lo < vlo or hi > vhi:
        raise ModelError(
            f"knee range [{lo:g}, {hi:g}] rad leaves a chamber with < 5 % of its volume; "
            f"with these hyd_* values the range must lie within [{vlo:.3g}, {vhi:.3g}] rad"
        )
    cr = model.actuator_ctrlrange[cyl]
    if model.actuator_ctrllimited[cyl] and (cr[0] > -hyd.valve_limit or cr[1] < hyd.valve_limit):
        raise ModelError(
            f"actuator 'cylinder' ctrlrange {cr.tolist()} is narrower than hyd_valve_limit = {hyd.valve_limit:g}"
        )

    plugin_ids = PluginIds(
        cylinder=cyl,
        friction=fric,
        act_adr=int(model.actuator_actadr[cyl]),
        qpos_adr=int(model.jnt_qposadr[knee]),
        dof_adr=int(model.jnt_dofadr[knee]),
    )
    mech = _mechanics(model, knee, hmi, body_ids, hyd)
    return KneeExoModel(
        model=model,
        hyd=hyd,
        mech=mech,
        plugin_ids=plugin_ids,
        path=path,
        sha256=sha,
        human_qpos=int(model.jnt_qposadr[human]),
        human_dof=int(model.jnt_dofadr[human]),
        key_home=key,
        body_ids=body_ids,
        site_ids=site_ids,
        sensor_adr=sensor_adr,
        edits=edits,
        valve_sheet=valve_datasheet_from_model(model),
        human=human_impedance(model, int(model.jnt_dofadr[human])) if edits.get("human_model") == "impedance" else None,
    )


def _check_hmi_coupling(model: mujoco.MjModel, knee: int, human: int, hmi: int) -> None:
    """The tendon must measure q_h − q (coefficient +1 on human_knee, −1 on knee)."""
    data = mujoco.MjData(model)
    data.qpos[model.jnt_qposadr[knee]] = 0.1
    data.qpos[model.jnt_qposadr[human]] = 0.3
    mujoco.mj_kinematics(model, data)
    mujoco.mj_tendon(model, data)
    if abs(float(data.ten_length[hmi]) - 0.2) > 1e-12:
        raise ModelError("tendon 'hmi' must be <fixed> with coef 1 on joint human_knee and -1 on joint knee")


def _mechanics(model, knee: int, hmi: int, body_ids, hyd: HydraulicParams) -> MechanicalSummary:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # q = 0; no callbacks installed, actuator forces are 0
    dof = int(model.jnt_dofadr[knee])
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    shank = body_ids[1]
    anchor = data.xanchor[knee]
    com = data.subtree_com[shank]
    lever = math.hypot(com[0] - anchor[0], com[2] - anchor[2])
    g = float(np.linalg.norm(model.opt.gravity))
    return MechanicalSummary(
        J_kgm2=float(full[dof, dof]),
        gravity_nm=float(model.body_subtreemass[shank] * g * lever),
        damping_nms=float(np.ravel(model.dof_damping)[dof]),
        coulomb_nm=hyd.coulomb_nm,
        interface_stiffness_nm_rad=float(np.ravel(model.tendon_stiffness)[hmi]),
        payload_kg=float(model.body_mass[body_ids[2]]),
    )
