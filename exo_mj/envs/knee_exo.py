"""Gymnasium environments of the knee exoskeleton, built on :class:`exo_mj.plant.Plant`.

Two environments share one plant loop (docs/ecosystem.md has the tables with units):

* :class:`KneeExoValveEnv` (``exo_mj/KneeExoValve-v0``): the action is the valve command
  u ∈ [−1, 1], held for one sample ts (10 ms by default);
* :class:`KneeExoMotionEnv` (``exo_mj/KneeExoMotion-v0``): the action is the motion reference
  (x2d [rad], ẋ2d [rad/s]) for the experiment's built-in low-level loop (C1, C2 or C3), so a
  learned high-level force controller takes the place of FDRC/FARC.

One step is one sample of the loop of :func:`exo_mj.sim.simulate`, with the policy in the
controller's place::

    meas_k            → policy → action_k → u_k (the low-level loop, Motion env only)
    plant.hold(u_k);  truth_k = plant.truth();  plant.advance();  meas_(k+1) = plant.measure()

so an episode of the Motion env driven by the paper's force loop and reference filter
(:class:`exo_mj.envs.baseline.ARCPolicy`) is the run of ``exo-mj run`` with the same seed,
bit for bit (the motion loop is stepped through its generic ``step``, which the fused cascade
of ``exo-mj run`` equals bit for bit, tests/test_control_native.py).

Reward of step k (ground truth, not the noisy sensor)::

    r_k = −w_force·F_hm(t_(k+1))² − w_effort·u_k²   [F_hm in N·m, u normalised]

minus, on termination, the price of the samples left: w_force·F_pen²·(n − k − 1) with
F_pen = ``terminal_penalty_f_hm_nm``, so that ending an episode early never pays.

Episodes end ``terminated`` when the plant diverges (non-finite state or a chamber above
``hyd_max_pressure_pa``) or the knee stays at an end stop (within 1 mrad) for
``end_stop_hold_s``, and ``truncated`` after ``episode_s``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..control.cascade import CascadeController
from ..experiments import ExperimentConfig, build_experiment, configure, human_motion
from ..measurement import Measurement
from ..metrics import run_metrics
from ..model import KneeExoModel
from ..params import MAX_DURATION_S, SensorParams
from ..plant import Plant, PlantTruth, SimulationDiverged
from ..sim import SETTLE_S
from ..trajectory import TrajectoryBuffer

#: Experiments an episode may run (Set1 has no human to interact with).
ENV_EXPERIMENTS = ("set2", "set3", "set4")
#: Keys of ``reset(options=...)``; each applies to that episode only.
RESET_OPTIONS = ("experiment", "payload_kg", "model_path", "human")
#: Optional observation entries after the Measurement fields, with their units.
EXTRAS = {
    "u_prev": "valve command that acted over the last sample [-] (0 after reset)",
    "time_left_s": "simulated time left in the episode [s]",
}
#: Observation bounds of each Measurement field: what the rig's sensors can report before a run is
#: stopped as diverged (t_s is bounded by the episode instead).
OBSERVATION_BOUNDS = {
    "t_s": (0.0, math.inf),
    "q_rad": (-math.pi, math.pi),  # encoder angle, one turn
    "qdot_rad_s": (-100.0, 100.0),  # velocity estimate; the shank never comes near
    "f_hm_nm": (-1000.0, 1000.0),  # interaction torque sensor range (assumed)
    "p1_pa": (-1e6, 1e8),  # transducers: the run stops above hyd_max_pressure_pa (35 MPa); noise below 0
    "p2_pa": (-1e6, 1e8),
}
END_STOP_MARGIN_RAD = 1e-3  #: the knee is "at an end stop" within this of its range (as the run metrics)
MOTION_ACTION_MARGIN_RAD = 0.1  #: the x2d bounds are the knee range widened by this [rad]
MOTION_ACTION_MAX_RAD_S = 20.0  #: bound of ẋ2d [rad/s]; the reference filter of FARC stays far below


def _finite_float(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} must be a number in [{lo:g}, {hi:g}]") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name} = {value!r} must be a finite number in [{lo:g}, {hi:g}]")
    return v


class KneeExoEnv(gym.Env):
    """What both environments share: the plant, episodes, observation, reward and rendering.

    Args:
        experiment: default experiment of an episode, one of :data:`ENV_EXPERIMENTS`; its
            defaults (payload of Set4, low-level loop) are those of ``exo-mj run``.
        episode_s: episode length [s] (whole samples); also the duration the human motion of
            ``exo-mj run --duration`` is built for.
        payload_kg: payload mass [kg]; None = the experiment's default.
        model_path: MJCF file; None = the embedded model.
        human: human intent, one of :data:`exo_mj.experiments.HUMAN_MOTIONS`.
        w_force: weight of F_hm² in the reward [1/(N·m)²].
        w_effort: weight of u² in the reward [-].
        terminal_penalty_f_hm_nm: F_pen of the termination price [N·m] (module docstring).
        end_stop_hold_s: time at an end stop that terminates the episode [s].
        settle_s: settling before t = 0 under the experiment's own cascade, with the human
            still [s] (default exo_mj.sim.SETTLE_S, as ``exo-mj run``; 0: start from the static
            holding state, the policy in charge from the first sample).
        sensors: sampling, quantisation and noise (ts is the step of the environment).
        extras: names of :data:`EXTRAS` appended to the observation, in this order.
        native_plugin: hydraulic plugin, as :class:`exo_mj.plant.Plant` (same results).
        render_mode: None or "rgb_array" (:mod:`exo_mj.render`).
        width, height: frame size of ``render`` [px].
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(
        self,
        experiment: str = "set3",
        *,
        episode_s: float = 10.0,
        payload_kg: float | None = None,
        model_path: str | Path | None = None,
        human: str = "smooth_random",
        w_force: float = 1.0,
        w_effort: float = 0.01,
        terminal_penalty_f_hm_nm: float = 10.0,
        end_stop_hold_s: float = 0.5,
        settle_s: float = SETTLE_S,
        sensors: SensorParams = SensorParams(),
        extras: Sequence[str] = (),
        native_plugin: bool | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode = {render_mode!r}; valid: None, {self.metadata['render_modes']}")
        unknown = [e for e in extras if e not in EXTRAS]
        if unknown:
            raise ValueError(f"unknown observation extras {unknown}; valid: {sorted(EXTRAS)}")
        self.render_mode = render_mode
        self.sensors = sensors
        self.ts = sensors.sample_time_s
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.ts)}
        self.w_force = _finite_float("w_force", w_force, 0.0)
        self.w_effort = _finite_float("w_effort", w_effort, 0.0)
        self.terminal_penalty_f_hm_nm = _finite_float("terminal_penalty_f_hm_nm", terminal_penalty_f_hm_nm, 0.0)
        self.end_stop_hold_s = _finite_float("end_stop_hold_s", end_stop_hold_s, 0.0)
        self.settle_s = _finite_float("settle_s", settle_s, 0.0, MAX_DURATION_S)
        self.settled_state = None  #: the cascade's state at t = 0 after settling (None: no settling)
        self.settled_saturated = False  #: whether its last settling command saturated
        self.extras = tuple(extras)
        self.native_plugin = native_plugin
        self.width, self.height = int(width), int(height)
        self._defaults = {"experiment": experiment, "payload_kg": payload_kg, "model_path": model_path, "human": human}
        self.episode_s = _finite_float("episode_s", episode_s, self.ts)
        self.n_samples = int(round(self.episode_s / self.ts))
        # Checks the defaults and builds the first plant, so the spaces know the knee's range.
        cfg = self._config(self._defaults, seed=0)
        self._km: KneeExoModel | None = None
        self._key: tuple | None = None
        self._plant: Plant | None = None
        self._build(cfg, model_path)
        # Bounds per Measurement field (see OBSERVATION_BOUNDS), then the extras.
        bounds = [OBSERVATION_BOUNDS[f] for f in Measurement._fields]
        vlim = self.km.hyd.valve_limit
        bounds += [(-vlim, vlim) if e == "u_prev" else (0.0, self.episode_s) for e in self.extras]
        low = np.array([b[0] for b in bounds], dtype=np.float64)
        high = np.array([b[1] for b in bounds], dtype=np.float64)
        low[0], high[0] = 0.0, self.episode_s + self.ts
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self.action_space = self._action_space()
        self._renderer = None
        self._k = -1  # current sample; -1: not reset
        self._done = True

    # -- configuration ------------------------------------------------------------------------
    def _config(self, chosen: dict[str, Any], seed: int) -> ExperimentConfig:
        exp = chosen["experiment"]
        if exp not in ENV_EXPERIMENTS:
            raise ValueError(
                f"experiment {exp!r} is not an environment experiment; valid: {', '.join(ENV_EXPERIMENTS)}"
            )
        return configure(
            exp,
            low=self._low_override(),
            payload_kg=chosen["payload_kg"],
            duration_s=self.episode_s,
            seed=seed,
            human_kind=chosen["human"],
        )

    def _low_override(self) -> str | None:
        return None

    def _build(self, cfg: ExperimentConfig, model_path: str | Path | None = None) -> None:
        """Plant and controller of ``cfg``; the model is loaded again only when it changes."""
        key = (None if model_path is None else str(model_path), cfg.payload_kg, cfg.experiment, cfg.low)
        if key == self._key:
            return
        km, controller, _ = build_experiment(cfg, model_path=model_path, sensors=self.sensors)
        self._close_plant()
        self._km, self._cascade, self._key = km, controller, key
        self._plant = Plant(km, self.sensors, native_plugin=self.native_plugin)
        self._plant.__enter__()  # left in _close_plant (model change, close)

    def _close_plant(self) -> None:
        plant, self._plant = self._plant, None
        if plant is not None:
            plant.__exit__(None, None, None)

    @property
    def km(self) -> KneeExoModel:
        """The model of the current episode."""
        assert self._km is not None
        return self._km

    @property
    def cascade(self) -> CascadeController:
        """The paper's cascade of the current episode's experiment, as ``exo-mj run`` builds it
        (force loop, reference filter and motion loop; the Motion env runs its motion loop)."""
        return self._cascade

    # -- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode settled (as ``exo-mj run``: ``settle_s`` of the experiment's cascade
        with the human still, then the policy from t = 0); ``seed`` seeds the human motion and
        the sensor noise, as ``exo-mj run --seed``; ``options`` (keys :data:`RESET_OPTIONS`)
        choose experiment, payload, model file and human motion for this episode."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; valid: {list(RESET_OPTIONS)}")
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed = {seed!r} must be a whole number >= 0")
        chosen = {**self._defaults, **options}
        cfg = self._config(chosen, seed=int(seed))
        self._build(cfg, chosen["model_path"])
        self.cfg = cfg
        human = human_motion(cfg.seed, cfg.duration_s, cfg.human_kind)
        plant = self._plant
        # One sample more than the episode: the observation after the last step.  Before t = 0
        # the experiment's own cascade settles plant and controller with the human still, as
        # exo-mj run does (exo_mj.sim.SETTLE_S); the policy takes over at t = 0.
        n_settle = int(round(self.settle_s / self.ts))
        plant.reset(human, self.n_samples + 1, seed=cfg.seed, settle_samples=n_settle)
        self.settled_state = None
        self.settled_saturated = False
        for j in range(n_settle):
            meas = plant.measure()
            if j == 0:
                self._cascade.reset(meas)
            plant.hold(self._cascade.update(meas))
            plant.advance()
        if n_settle:
            self.settled_state = self._cascade.state
            self.settled_saturated = self._cascade.saturated
        self._k = 0
        self._done = False
        self._u_prev = 0.0
        self._clipped = 0
        self._at_stop = 0
        self._stop_limit = max(1, int(math.ceil(self.end_stop_hold_s / self.ts - 1e-9)))
        self._range = self.km.q_range_rad
        self._buf = TrajectoryBuffer.for_run(PlantTruth._fields, self._diagnostic_names, self.n_samples)
        self._meas = plant.measure()
        self._reset_controller(self._meas)
        return self._observation(), {"t_s": 0.0, "seed": cfg.seed, "experiment": cfg.experiment}

    def step(self, action):
        if self._k < 0:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended; call reset()")
        act, clipped = self._check_action(action)
        self._clipped += clipped
        plant, meas, k = self._plant, self._meas, self._k
        u, diag = self._command(act, meas)
        plant.hold(u)
        truth = plant.truth()
        self._buf.record(truth, meas, diag)
        u_acting = truth.u
        terminated, status, message = False, "running", ""
        try:
            plant.advance()
        except SimulationDiverged as exc:
            terminated, status, message = True, "failed", str(exc)
        if not terminated:
            self._k = k + 1
            self._meas = plant.measure()
            after = plant.truth()
            reward = -self.w_force * after.f_hm**2 - self.w_effort * u_acting**2
            lo, hi = self._range
            at_stop = after.q_rad <= lo + END_STOP_MARGIN_RAD or after.q_rad >= hi - END_STOP_MARGIN_RAD
            self._at_stop = self._at_stop + 1 if at_stop else 0
            if self._at_stop >= self._stop_limit:
                terminated, status = True, "end_stop"
                message = f"the knee stayed at an end stop for {self._at_stop * self.ts:.3f} s"
        else:
            reward = -self.w_effort * u_acting**2
        if terminated:
            left = self.n_samples - k - 1
            reward -= self.w_force * self.terminal_penalty_f_hm_nm**2 * left
        truncated = not terminated and self._k >= self.n_samples
        self._u_prev = u_acting
        info: dict[str, Any] = {
            "truth": truth._asdict(),
            "u": u_acting,
            "action_clipped": bool(clipped),
            "actions_clipped": self._clipped,
            **self._step_info(),
        }
        if terminated or truncated:
            self._done = True
            km = self.km
            info["status"] = status if terminated else "completed"
            info["message"] = message or "ok"
            info["metrics"] = run_metrics(self._buf.trajectory(), km.hyd.valve_limit, km.hyd.cavitation_pa, self._range)
        return self._observation(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from ..render import FrameRenderer

        if self._renderer is None or self._renderer.model is not self.km.model:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = FrameRenderer(self.km, self.width, self.height)
        return self._renderer.render_qpos(self._plant.data.qpos)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._close_plant()
        self._key = None

    def __del__(self) -> None:
        # An environment dropped without close() must not leave its plugin bound in the process.
        with contextlib.suppress(Exception):
            self._close_plant()

    # -- pieces -------------------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        m = self._meas
        extra = {"u_prev": self._u_prev, "time_left_s": (self.n_samples - self._k) * self.ts}
        return np.array([*m, *(extra[e] for e in self.extras)], dtype=np.float64)

    def _check_action(self, action) -> tuple[np.ndarray, bool]:
        space = self.action_space
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action {action!r} is not numeric; expected shape {space.shape}") from None
        if a.shape != space.shape:
            a = a.reshape(space.shape) if a.size == math.prod(space.shape) and a.ndim <= 1 else None
            if a is None:
                raise ValueError(f"action of shape {np.shape(action)}; expected shape {space.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {a.tolist()} is not finite; valid: {space.low.tolist()} .. {space.high.tolist()}")
        c = np.clip(a, space.low, space.high)
        return c, bool(np.any(c != a))

    _diagnostic_names: tuple[str, ...] = ()

    def _reset_controller(self, meas: Measurement) -> None:
        pass

    def _step_info(self) -> dict[str, Any]:
        return {}

    def _action_space(self) -> spaces.Box:
        raise NotImplementedError

    def _command(self, action: np.ndarray, meas: Measurement) -> tuple[float, dict[str, float]]:
        raise NotImplementedError


class KneeExoValveEnv(KneeExoEnv):
    """``exo_mj/KneeExoValve-v0``: the action is the valve command u ∈ [−1, 1] (shape (1,))."""

    def _action_space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def _command(self, action, meas):
        return float(action[0]), {}


class KneeExoMotionEnv(KneeExoEnv):
    """``exo_mj/KneeExoMotion-v0``: the action is (x2d [rad], ẋ2d [rad/s]) for the built-in
    low-level loop; ``low`` chooses it (default: the experiment's, C1 for Set2, else C3).

    The action bounds are the knee range widened by MOTION_ACTION_MARGIN_RAD and
    ±MOTION_ACTION_MAX_RAD_S, fixed by the model the environment is made with.  ``info``
    carries the loop's unsaturated command ``u_raw`` and ``saturated`` (its command was
    clipped to the valve limit): a force loop with anti-windup (FARC) holds its adaptation
    after such a sample.
    """

    _diagnostic_names = ("x2d", "x2d_dot", "u_raw")

    def __init__(self, experiment: str = "set3", *, low: str | None = None, **kwargs: Any) -> None:
        self.low = low
        super().__init__(experiment, **kwargs)

    def _low_override(self) -> str | None:
        return self.low

    def _action_space(self) -> spaces.Box:
        lo, hi = self.km.q_range_rad
        m, v = MOTION_ACTION_MARGIN_RAD, MOTION_ACTION_MAX_RAD_S
        return spaces.Box(np.array([lo - m, -v]), np.array([hi + m, v]), dtype=np.float64)

    def _reset_controller(self, meas: Measurement) -> None:
        self._motion = self.cascade.motion_loop
        settled = self.settled_state
        self._motion_state = self._motion.initial_state() if settled is None else settled.motion
        self._u_raw, self._saturated = 0.0, self.settled_saturated

    def _command(self, action, meas):
        x2d, x2d_dot = float(action[0]), float(action[1])
        self._motion_state, out = self._motion.step(self._motion_state, meas, x2d, x2d_dot)
        self._u_raw, self._saturated = out.u_raw, out.u != out.u_raw
        return out.u, {"x2d": x2d, "x2d_dot": x2d_dot, "u_raw": out.u_raw}

    def _step_info(self) -> dict[str, Any]:
        return {"u_raw": self._u_raw, "saturated": self._saturated}
