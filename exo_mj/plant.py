"""The plant, one sample at a time: MuJoCo knee, hydraulic actuator, sensors and human coupling.

A :class:`Plant` owns everything the simulation loop must not know about: the ``MjData``, the
hydraulic plugin and its activation layout (``act[a : a + 3] = [P1, P2, x_v]``), the MjData
indices of the knee and the human limb, the sensor suite and its random stream, the valve
command's delay line, and the initial state.  It runs at the sample time ts of the sensors::

    with Plant(km, sensors) as plant:
        plant.reset(human, n_samples, seed=0)
        for k in range(n_samples):
            meas = plant.measure()               # human placed at q_h(t_k), sensors sampled
            plant.hold(controller.update(meas))  # the command acting during [t_k, t_k + ts)
            truth = plant.truth()                # ground truth at t_k, with that command
            plant.advance()                      # ts/dt physics steps, divergence check

:mod:`exo_mj.sim` runs this loop with a recorder.  Ground truth at t_k is the state before
the step and the command that acts after it; a new plant signal is one more field of
:class:`PlantTruth` (and so one more column of every trajectory).

The human limb is a motion source (``km.human is None``, the default): at every sample its
angle is set to the intent q_h(t_k) and its velocity to (q_h(t_(k+1)) − q_h(t_k))/ts.  MuJoCo
carries it on between samples; the HMI spring hardly decelerates the heavy limb, so it moves
at nearly constant velocity and is exactly on the intent at the sampling instants.

The impedance human (``km.human``, :class:`exo_mj.human.HumanImpedance`) is not placed: its
limb moves under its own inertia, the interface spring and the muscle, whose set point the
plant puts at r = q_h(t_k) + (B_h/K_h)·v_k with rate v_k = (q_h(t_(k+1)) − q_h(t_k))/ts at
every sample.  Either way the interaction torque is that of the HMI tendon,
F_hm = K·(θ_h − q) with θ_h the limb's angle (= q_h(t_k) for the motion source).
"""

from __future__ import annotations

import contextlib
import math
from collections import deque
from typing import NamedTuple, Protocol

import mujoco
import numpy as np

from .hydraulics import cylinder_torque_kernel, null_pressures, param_vector
from .measurement import Measurement
from .model import KneeExoModel
from .params import ParameterError, SensorParams
from .sensors import SensorSuite

_new_tuple = tuple.__new__

MAX_DELAY_SAMPLES = 100  #: longest valve-command delay line [samples]


class SimulationDiverged(RuntimeError):
    """The plant state became non-finite or non-physical (or the command did)."""


class HumanMotion(Protocol):
    """The human's intent q_h(t): angles [rad] and velocities [rad/s] at the times ``t_s``."""

    def __call__(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class PlantTruth(NamedTuple):
    """Ground truth at one sampling instant t_k; the field names are the CSV column names.

    Attributes:
        t_s: sampling instant t_k = k·ts [s].
        q_rad: knee angle [rad].
        qdot_rad_s: knee velocity [rad/s]: MuJoCo's qvel, which the leapfrog step of the
            hydraulics makes the mean velocity of the last physics step (dt/2 behind t_k).
        qh_rad: human limb angle θ_h [rad]: the intent q_h(t_k) for the motion source, the
            limb's own angle for the impedance human.
        f_hm: interaction torque K·(θ_h − q) about the knee [N·m].
        p1_pa: chamber-1 absolute pressure [Pa].
        p2_pa: chamber-2 absolute pressure [Pa].
        u: valve command acting during [t_k, t_k + ts), after saturation to ±valve_limit and
            the delay line (normalised valve units).
        xv: spool position, in the units of u.
        tau_cyl_nm: cylinder torque −h·(A1·P1 − A2·P2) on the knee [N·m] (Eq. 1).
    """

    t_s: float
    q_rad: float
    qdot_rad_s: float
    qh_rad: float
    f_hm: float
    p1_pa: float
    p2_pa: float
    u: float
    xv: float
    tau_cyl_nm: float


def substeps_per_sample(km: KneeExoModel, sample_time_s: float) -> int:
    """ts/dt, which must be a whole number of physics steps."""
    ratio = sample_time_s / km.dt_s
    n = int(round(ratio))
    if n < 1 or abs(ratio - n) > 1e-9 * max(1.0, ratio):
        raise ParameterError(
            f"sample time {sample_time_s:g} s is not a whole multiple of the physics step {km.dt_s:g} s"
        )
    return n


def initial_state(
    km: KneeExoModel,
    data: mujoco.MjData,
    q0_rad: float,
    qh0_rad: float,
    initial_act: tuple[float, float, float] | None = None,
) -> None:
    """Reset ``data`` to keyframe 'home', place knee and human at rest, and set the chamber
    pressures that hold the knee statically (valve at its null, spool centred), or
    ``initial_act`` = (P1 [Pa], P2 [Pa], x_v [-]) when given."""
    m = km.model
    mujoco.mj_resetDataKeyframe(m, data, km.key_home)
    data.qpos[km.knee_qpos] = q0_rad
    data.qpos[km.human_qpos] = qh0_rad
    data.qvel[:] = 0.0
    # Holding torque: gravity minus the human spring at rest.
    tau_hold = km.mech.gravity_nm * math.sin(q0_rad) - km.mech.interface_stiffness_nm_rad * (qh0_rad - q0_rad)
    p1, p2 = null_pressures(tau_hold, km.hyd)
    a = km.plugin_ids.act_adr
    data.act[a : a + 3] = (p1, p2, 0.0) if initial_act is None else initial_act
    data.ctrl[:] = 0.0
    mujoco.mj_forward(m, data)


def _index(ids: tuple[int, ...]) -> slice | np.ndarray:
    """A slice when the ids are consecutive (copying through a slice is cheaper than fancy indexing)."""
    if list(ids) == list(range(ids[0], ids[0] + len(ids))):
        return slice(ids[0], ids[0] + len(ids))
    return np.array(ids)


class Plant:
    """The knee exoskeleton as a sampled system (see the module docstring).

    Args:
        km: validated model.
        sensors: sample time ts, quantisation and noise of the sensors.
        delay_samples: computation/transport delay of the valve command in whole samples, in
            [0, MAX_DELAY_SAMPLES]: the command held at t_k acts from t_(k+delay); zeros act
            until then.
        native_plugin: the hydraulic plugin (:meth:`KneeExoModel.plugin`): None = native if
            numba loads, True = native, False = the readable Python one; same results.

    The plant is a context manager: entering borrows the model's ``MjData`` and installs the
    hydraulic plugin, leaving uninstalls it and gives the data back.  :meth:`reset` must be
    called inside, before the first sample, and may be called again to start over.
    """

    def __init__(
        self,
        km: KneeExoModel,
        sensors: SensorParams = SensorParams(),
        *,
        delay_samples: int = 0,
        native_plugin: bool | None = None,
    ) -> None:
        if not (native_plugin is None or isinstance(native_plugin, bool)):
            raise ParameterError(f"native_plugin = {native_plugin!r} must be True, False or None")
        if not (isinstance(delay_samples, int) and 0 <= delay_samples <= MAX_DELAY_SAMPLES):
            raise ParameterError(
                f"delay_samples = {delay_samples!r} must be a whole number in [0, {MAX_DELAY_SAMPLES}]"
            )
        self.km = km
        self.sensor_params = sensors
        self.sample_time_s = sensors.sample_time_s
        self.substeps = substeps_per_sample(km, self.sample_time_s)
        self.delay_samples = delay_samples
        self.native_plugin = native_plugin
        m = km.model
        self.body_names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in km.body_ids)
        self.site_names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in km.site_ids)
        self._body_ids = _index(km.body_ids)
        self._site_ids = _index(km.site_ids)
        # Indices and constants, bound once: measure/hold/truth/advance run every sample.
        self._kq, self._kd = km.knee_qpos, km.knee_dof
        self._hq, self._hd = km.human_qpos, km.human_dof
        self._a = km.plugin_ids.act_adr
        self._cyl = km.plugin_ids.cylinder
        self._stiff = km.mech.interface_stiffness_nm_rad
        self._muscle = km.human  # None: the human limb is a motion source
        self._prm = param_vector(km.hyd)
        self._vlim = km.hyd.valve_limit
        self._pmax = km.hyd.max_pressure_pa
        self._model = m
        self._stack: contextlib.ExitStack | None = None
        self._data: mujoco.MjData | None = None
        self._pending: deque[float] | None = None  # commands held but not yet acting
        self._u = 0.0  # the command acting now
        # (t, q, q_h, F_hm, P1, P2, x_v) as measure() read them at the current sample, for truth()
        self._sampled: tuple[float, ...] | None = None
        self._qh: list[float] = []  # human intent q_h(t_k) [rad], k = 0..n
        self._qh_vel: list[float] = []  # (q_h(t_(k+1)) − q_h(t_k))/ts [rad/s]
        self._n = 0  # samples of the human intent available since reset (0: not reset)
        self._k = 0  # current sample
        self._k0 = 0  # the sample at t = 0 (after the settling samples)

    # -- context manager ------------------------------------------------------------------
    def __enter__(self) -> Plant:
        if self._stack is not None:
            raise RuntimeError("this Plant is already entered")
        with contextlib.ExitStack() as stack:
            d = stack.enter_context(self.km.borrow_data())
            stack.enter_context(self.km.plugin(d, fast=self.native_plugin))
            self._stack = stack.pop_all()
        self._data = d
        # Views bound once; Python floats in the per-sample code (numpy scalars are slower).
        self._qpos, self._qvel, self._act, self._ctrl = d.qpos, d.qvel, d.act, d.ctrl
        self._xpos, self._xquat, self._site_xpos = d.xpos, d.xquat, d.site_xpos
        return self

    def __exit__(self, *exc) -> None:
        stack, self._stack, self._data, self._n = self._stack, None, None, 0
        if stack is not None:
            stack.__exit__(*exc)

    # -- the sampled-system interface ---------------------------------------------------
    def reset(
        self,
        human: HumanMotion,
        n_samples: int,
        *,
        seed: int = 0,
        q0_rad: float | None = None,
        settle_samples: int = 0,
        initial_act: tuple[float, float, float] | None = None,
    ) -> None:
        """Start a run of ``n_samples`` samples at t = 0, after ``settle_samples`` samples of
        settling before it.

        The human intent is sampled once at t_k = k·ts, k = 0..n_samples; the knee starts at
        rest at ``q0_rad`` (default q_h(0)) with the static holding pressures; the sensor
        noise gets a Generator of its own seeded with ``seed`` (the only randomness); the
        delay line is filled with zeros.  ``initial_act``: (P1 [Pa], P2 [Pa], x_v [-]) instead
        of the holding pressures and the centred spool.  Settling samples come first, at
        t = −settle_samples·ts … −ts, with the human held still at q_h(0): the loop runs
        through them like through any sample, so plant and controller reach t = 0 in their
        closed-loop equilibrium at the initial posture.
        """
        d = self._require_data()
        if not (isinstance(n_samples, int) and n_samples >= 1):
            raise ParameterError(f"n_samples = {n_samples!r} must be a whole number ≥ 1")
        if not (isinstance(settle_samples, int) and settle_samples >= 0):
            raise ParameterError(f"settle_samples = {settle_samples!r} must be a whole number ≥ 0")
        ts = self.sample_time_s
        qh, _ = human(np.arange(n_samples + 1) * ts)
        if not np.all(np.isfinite(qh)):
            raise ParameterError("the human motion produced non-finite angles")
        if settle_samples:
            qh = np.concatenate((np.full(settle_samples, qh[0]), qh))
        q0 = float(qh[0]) if q0_rad is None else float(q0_rad)
        initial_state(self.km, d, q0, float(qh[0]), initial_act)
        suite = SensorSuite(self.sensor_params, np.random.default_rng(seed))
        suite.reset(q0)
        self._measure = suite.measure
        self._qh = qh.tolist()
        self._qh_vel = (np.diff(qh) / ts).tolist()  # constant between samples: exact at the samples
        self._pending = deque([0.0] * self.delay_samples) if self.delay_samples else None
        self._n = settle_samples + n_samples
        self._k = 0
        self._k0 = settle_samples  # the sample at t = 0
        self._u = 0.0  # initial_state closed the valve
        self._sampled = None

    def measure(self) -> Measurement:
        """Place the human limb for the current sample and read the sensors there."""
        k = self._k
        if k >= self._n:
            self._require_data()
            if not self._n:
                raise RuntimeError("Plant.reset must be called before the first sample")
            raise IndexError(f"sample {k} is past the {self._n} samples the plant was reset for")
        qh = self._qh[k]
        if self._muscle is None:
            self._qpos[self._hq] = qh
            self._qvel[self._hd] = self._qh_vel[k]
        else:
            qh = self._pull_limb(qh, self._qh_vel[k])
        q = self._qpos.item(self._kq)
        a = self._a
        p1, p2, xv = self._act[a : a + 3].tolist()
        t = (k - self._k0) * self.sample_time_s
        f = self._stiff * (qh - q)
        self._sampled = (t, q, qh, f, p1, p2, xv)
        return self._measure(t, q, f, p1, p2)

    def _pull_limb(self, qh: float, vh: float) -> float:
        """Impedance human: aim the muscle at the intent (angle ``qh`` [rad], rate ``vh``
        [rad/s] over this sample) and return the limb's own angle [rad]."""
        m = self._muscle
        self._act[m.act_adr] = qh + m.lead_s * vh
        self._ctrl[m.actuator] = vh
        return self._qpos.item(self._hq)

    def hold(self, u: float) -> None:
        """Apply the valve command ``u`` for the current sample: saturated to ±valve_limit,
        through the delay line, then held (zero-order) over the next :meth:`advance`."""
        u = float(u)
        if not math.isfinite(u):
            t = (self._k - self._k0) * self.sample_time_s
            raise SimulationDiverged(f"controller returned u = {u} at t = {t:.4f} s")
        vlim = self._vlim
        u = vlim if u > vlim else (-vlim if u < -vlim else u)
        if self._pending is not None:
            self._pending.append(u)
            u = self._pending.popleft()
        self._ctrl[self._cyl] = self._u = u

    def truth(self) -> PlantTruth:
        """Ground truth at the current sample (before :meth:`advance`): the state and human
        angle that :meth:`measure` read at this sample (read afresh if it was not called), the
        command that acts, the spool position and the cylinder torque."""
        sampled = self._sampled
        if sampled is None:
            k = self._k
            qh = self._qh[k] if self._muscle is None else self._qpos.item(self._hq)
            q = self._qpos.item(self._kq)
            a = self._a
            p1, p2, xv = self._act[a : a + 3].tolist()
            sampled = ((k - self._k0) * self.sample_time_s, q, qh, self._stiff * (qh - q), p1, p2, xv)
        t, q, qh, f, p1, p2, xv = sampled
        tau = cylinder_torque_kernel(p1, p2, self._prm)
        # tuple.__new__ skips the NamedTuple's generated __new__, a Python function
        return _new_tuple(PlantTruth, (t, q, self._qvel.item(self._kd), qh, f, p1, p2, self._u, xv, tau))

    def advance(self) -> None:
        """Integrate one sample (ts/dt physics steps with the held command) and move to the
        next sample; raises SimulationDiverged if the state is non-finite or a chamber
        pressure reached ``hyd_max_pressure_pa``."""
        mujoco.mj_step(self._model, self._data, nstep=self.substeps)
        k = self._k
        self._k = k + 1
        self._sampled = None
        qn, qdn = self._qpos.item(self._kq), self._qvel.item(self._kd)
        a, pmax = self._a, self._pmax
        p1n, p2n = self._act.item(a), self._act.item(a + 1)
        if not (math.isfinite(qn) and math.isfinite(qdn) and p1n < pmax and p2n < pmax):
            t_next = (k - self._k0) * self.sample_time_s + self.sample_time_s
            raise SimulationDiverged(
                f"plant diverged at t = {t_next:.4f} s: q = {qn:.6g} rad, "
                f"qdot = {qdn:.6g} rad/s, P1 = {p1n:.6g} Pa, P2 = {p2n:.6g} Pa "
                f"(limit {pmax:g} Pa), u = {self._u:.4g}"
            )

    def poses_into(self, body_pos_m: np.ndarray, body_quat: np.ndarray, site_pos_m: np.ndarray) -> None:
        """Copy the world poses of the bodies ``body_names`` (positions [m], quaternions w, x, y, z)
        and the positions of the sites ``site_names`` [m] into the given (n, 3), (n, 4) and
        (m, 3) arrays, for the 3D view.  They are the kinematics of MuJoCo's last evaluation:
        exact at t = 0, and from the start of the last physics step (dt before t_k) later on."""
        body_pos_m[:] = self._xpos[self._body_ids]
        body_quat[:] = self._xquat[self._body_ids]
        site_pos_m[:] = self._site_xpos[self._site_ids]

    @property
    def data(self) -> mujoco.MjData:
        """The MjData of the plant while it is entered (read it, e.g. to render; never step it)."""
        return self._require_data()

    def _require_data(self) -> mujoco.MjData:
        if self._data is None:
            raise RuntimeError("use the Plant inside 'with plant:' (it borrows MjData and installs the plugin)")
        return self._data
