"""Gymnasium environments of the knee exoskeleton (extra ``.[gym]``; docs/ecosystem.md).

Importing this package registers

* ``exo_mj/KneeExoValve-v0`` (:class:`~exo_mj.envs.knee_exo.KneeExoValveEnv`): action = valve
  command u ∈ [−1, 1] every 10 ms;
* ``exo_mj/KneeExoMotion-v0`` (:class:`~exo_mj.envs.knee_exo.KneeExoMotionEnv`): action =
  motion reference (x2d, ẋ2d) for the built-in low-level loop.

::

    import gymnasium as gym
    import exo_mj.envs  # noqa: F401  (registers the ids)

    env = gym.make("exo_mj/KneeExoValve-v0", episode_s=5.0)
"""

from __future__ import annotations

try:
    import gymnasium as gym
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    raise ImportError("exo_mj.envs needs gymnasium >= 1.0: pip install 'exo-mj[gym]'") from exc

from .knee_exo import ENV_EXPERIMENTS, EXTRAS, RESET_OPTIONS, KneeExoEnv, KneeExoMotionEnv, KneeExoValveEnv

IDS = {
    "exo_mj/KneeExoValve-v0": "exo_mj.envs.knee_exo:KneeExoValveEnv",
    "exo_mj/KneeExoMotion-v0": "exo_mj.envs.knee_exo:KneeExoMotionEnv",
}
for _id, _entry in IDS.items():
    if _id not in gym.registry:
        # Episode length is the environment's own episode_s (truncated there), not a TimeLimit.
        gym.register(id=_id, entry_point=_entry, disable_env_checker=False)
del _id, _entry

__all__ = [
    "ENV_EXPERIMENTS",
    "EXTRAS",
    "IDS",
    "RESET_OPTIONS",
    "KneeExoEnv",
    "KneeExoMotionEnv",
    "KneeExoValveEnv",
]
