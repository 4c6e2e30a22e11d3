"""The paper's high-level force loop as a policy for ``exo_mj/KneeExoMotion-v0``.

:class:`ARCPolicy` is FARC (or FDRC) followed by the reference filter, exactly the first two
stages of :class:`exo_mj.control.cascade.CascadeController` run through their generic
``step`` methods; the environment runs the third, the motion loop.  It takes the force loop
and filter of the cascade that the environment built for its experiment (the one
``exo-mj run`` builds), so an episode with it is the run, bit for bit (tests/test_env.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..control.force_loop import ForceLoop
from ..control.reference_filter import ReferenceFilter
from ..measurement import Measurement

_N_MEAS = len(Measurement._fields)


class ARCPolicy:
    """Force loop (Eqs. 7–14) → reference filter: observation → (x2d [rad], ẋ2d [rad/s]).

    Use::

        obs, info = env.reset(seed=0)
        policy = ARCPolicy.for_env(env)
        policy.reset(obs)
        while True:
            obs, r, term, trunc, info = env.step(policy(obs))
            policy.observe(info)
            if term or trunc:
                break

    ``observe`` passes the step's ``saturated`` flag on: like the cascade's anti-windup, the
    force loop holds θ̂ for the sample after one whose valve command saturated.
    """

    def __init__(self, force_loop: ForceLoop, reference_filter: ReferenceFilter) -> None:
        self.force_loop = force_loop
        self.reference_filter = reference_filter
        self._force = None
        self._filter = None
        self._saturated = False
        self._env: Any = None  #: the environment of for_env, whose settled state reset() takes

    @classmethod
    def for_env(cls, env: Any) -> ARCPolicy:
        """The force loop and filter of the environment's current experiment (call after reset)."""
        cascade = env.unwrapped.cascade
        policy = cls(cascade.force_loop, cascade.reference_filter)
        policy._env = env.unwrapped
        return policy

    def reset(self, obs: np.ndarray) -> None:
        """Start from the observation; for a policy made by :meth:`for_env`, from the state the
        environment's cascade settled to before t = 0 (what ``exo-mj run`` carries into t = 0)."""
        meas = Measurement._make(map(float, obs[:_N_MEAS]))
        settled = None if self._env is None else self._env.settled_state
        if settled is not None:
            self._force, self._filter = settled.force, settled.filter
            self._saturated = bool(self._env.settled_saturated)
            return
        self._force = self.force_loop.initial_state(meas.q_rad, meas.f_hm_nm)
        self._filter = self.reference_filter.initial_state(meas.q_rad)
        self._saturated = False

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self._force is None:
            raise RuntimeError("ARCPolicy: call reset(obs) first")
        t_s, f_hm = float(obs[0]), float(obs[3])
        self._force, out = self.force_loop.step(self._force, t_s, f_hm, adapt=not self._saturated)
        self._filter = self.reference_filter.step(self._filter, out.alpha1_rad)
        return np.array([self._filter.x2d_rad, self._filter.x2d_dot_rad_s])

    def observe(self, info: dict[str, Any]) -> None:
        """Take the step's ``saturated`` flag (the anti-windup of the cascade)."""
        self._saturated = bool(info["saturated"])
