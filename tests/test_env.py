"""The Gymnasium environments (exo_mj.envs): API compliance, the ARC baseline against
``exo-mj run`` bit for bit, episodes, seeding, bad input and vectorisation."""

from __future__ import annotations

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="the environments need the 'gym' extra (gymnasium >= 1.0)")

import exo_mj.envs  # noqa: E402, F401  (registers the ids)
from exo_mj.cli import main as cli_main  # noqa: E402
from exo_mj.envs.baseline import ARCPolicy  # noqa: E402
from exo_mj.plant import PlantTruth  # noqa: E402
from exo_mj.record import read_timeseries_csv  # noqa: E402

VALVE, MOTION = "exo_mj/KneeExoValve-v0", "exo_mj/KneeExoMotion-v0"


def _episode(env, make_policy, seed: int, options=None):
    obs, info = env.reset(seed=seed, options=options)
    policy = make_policy(env)
    policy.reset(obs)
    obs_list, infos = [obs], []
    while True:
        obs, _, term, trunc, info = env.step(policy(obs))
        policy.observe(info)
        obs_list.append(obs)
        infos.append(info)
        if term or trunc:
            return np.array(obs_list), infos, term, trunc


@pytest.mark.parametrize("env_id", [VALVE, MOTION])
def test_check_env_passes(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, episode_s=0.5)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("experiment", ["set3", "set2"])  # FARC+C3 and FARC+C1
def test_arc_baseline_through_motion_env_is_exo_mj_run(tmp_path, experiment):
    """FARC with the experiment's low-level loop, FARC as a policy of KneeExoMotion-v0, gives
    the run of ``exo-mj run`` with the same seed bit for bit: every ground-truth column and
    every measurement, and the same Table 1 metric."""
    duration, seed = 2.0, 4
    out = tmp_path / "run"
    argv = ["run", "--experiment", experiment, "--duration", str(duration), "--seed", str(seed), "--out", str(out)]
    assert cli_main([*argv, "--no-rrd"]) == 0
    run = read_timeseries_csv(out / "timeseries.csv")
    env = gym.make(MOTION, experiment=experiment, episode_s=duration)
    obs, infos, term, trunc = _episode(env, ARCPolicy.for_env, seed)
    assert trunc and not term and infos[-1]["status"] == "completed"
    assert len(infos) == run["t_s"].size
    for name in PlantTruth._fields:
        assert np.array_equal([i["truth"][name] for i in infos], run[name]), name
    for j, name in enumerate(("q_rad", "qdot_rad_s", "f_hm_nm", "p1_pa", "p2_pa"), start=1):
        assert np.array_equal(obs[:-1, j], run[f"meas_{name}"]), name
    assert infos[-1]["actions_clipped"] == 0
    assert np.ptp(run["u"]) > 0.1 and np.ptp(run["q_rad"]) > 0.05  # the loop did work
    import json

    want = json.loads((out / "result.json").read_text())["metrics"]["f_hm_nrms"]
    assert infos[-1]["metrics"]["f_hm_nrms"] == want
    env.close()


def test_reset_seed_fixes_human_and_noise():
    env = gym.make(VALVE, episode_s=0.3)
    actions = np.linspace(-0.2, 0.2, 30)[:, None]

    def rollout(seed):
        obs = [env.reset(seed=seed)[0]]
        for a in actions:
            obs.append(env.step(a)[0])
        return np.array(obs)

    a, b, c = rollout(7), rollout(7), rollout(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:, 3], c[:, 3])  # another human motion and other noise
    env.close()


def test_bad_actions_raise_and_out_of_range_is_clipped_and_counted():
    env = gym.make(VALVE, episode_s=0.3)
    env.reset(seed=0)
    for bad in ([np.nan], [np.inf], [0.1, 0.2], [[0.1], [0.2]], "x"):
        with pytest.raises(ValueError):
            env.step(bad)
    _, _, _, _, info = env.step([3.0])
    assert info["action_clipped"] and info["actions_clipped"] == 1 and info["u"] == 1.0
    _, _, _, _, info = env.step(np.array([0.5]))
    assert not info["action_clipped"] and info["actions_clipped"] == 1 and info["u"] == 0.5
    env.close()


def test_reset_options_choose_the_episode_and_unknown_ones_are_refused():
    env = gym.make(MOTION, episode_s=0.2)
    with pytest.raises(ValueError, match=r"valid: \['experiment', 'payload_kg', 'model_path', 'human'\]"):
        env.reset(seed=0, options={"payload": 1.0})
    with pytest.raises(ValueError, match="set2, set3, set4"):
        env.reset(seed=0, options={"experiment": "set1"})
    env.reset(seed=0, options={"experiment": "set4"})
    u = env.unwrapped
    assert u.km.mech.payload_kg == pytest.approx(1.72) and type(u.cascade.motion_loop).__name__ == "ARCMotionLoop"
    env.reset(seed=0, options={"experiment": "set2", "payload_kg": 0.5, "human": "sum_of_sines"})
    assert u.km.mech.payload_kg == 0.5 and type(u.cascade.motion_loop).__name__ == "PIDFeedforwardLoop"
    assert u.cfg.human_kind == "sum_of_sines"
    env.reset(seed=0)  # options apply to one episode: back to the defaults
    assert u.km.mech.payload_kg == 0.0 and u.cfg.experiment == "set3"
    env.close()


def test_sustained_end_stop_terminates_with_the_price_of_the_samples_left():
    """u = +1 drives the knee to its lower stop (u > 0 moves towards −q) and holds it there."""
    env = gym.make(VALVE, episode_s=5.0, end_stop_hold_s=0.2, terminal_penalty_f_hm_nm=10.0, w_force=1.0)
    env.reset(seed=0)
    n = env.unwrapped.n_samples
    for k in range(n):  # noqa: B007  (k, the last step, is used below)
        _, r, term, trunc, info = env.step([1.0])
        if term or trunc:
            break
    assert term and not trunc and info["status"] == "end_stop"
    lo = env.unwrapped.km.q_range_rad[0]
    assert info["truth"]["q_rad"] <= lo + 2e-3
    assert r <= -(10.0**2) * (n - k - 1)  # the price of the samples left
    assert "metrics" in info and info["metrics"]["end_stop_fraction"] > 0
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0])
    env.close()


def test_divergence_terminates(write_model):
    """A pressure limit 0.1 % above supply: the pressure peaks of bang-bang valve commands
    (the moving shank overruns the closing valve) trip it, and the episode is terminated."""
    from conftest import default_xml, set_numeric

    from exo_mj.model import load_model

    ps = load_model().hyd.supply_pressure_pa
    path = write_model(set_numeric(default_xml(), "hyd_max_pressure_pa", repr(ps * 1.001)))
    env = gym.make(VALVE, episode_s=3.0, model_path=path, end_stop_hold_s=10.0)
    assert env.unwrapped.km.path == path.resolve()  # the constructor's model, before any reset
    env.reset(seed=0)
    for k in range(300):
        _, r, term, trunc, info = env.step([1.0 if (k // 5) % 2 == 0 else -1.0])
        if term or trunc:
            break
    assert term and info["status"] == "failed" and "diverged" in info["message"]
    assert info["metrics"]["duration_s"] < 3.0
    env.close()


def test_an_env_dropped_without_close_unbinds_its_plugin():
    import gc

    from exo_mj.hydraulics import HydraulicPlugin

    before = HydraulicPlugin.bound_count()
    env = gym.make(VALVE, episode_s=0.2)
    env.reset(seed=0)
    assert HydraulicPlugin.bound_count() == before + 1
    del env
    gc.collect()
    assert HydraulicPlugin.bound_count() == before


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_runs_and_each_copy_is_the_env_alone(mode):
    """Two copies side by side in one process (sync) or in two (async) give what one env
    gives alone for the same seed and actions, bit for bit."""
    steps, seeds = 25, [3, 5]
    actions = np.sin(np.arange(steps) * 0.3)[:, None] * 0.3
    alone = []
    for s in seeds:
        env = gym.make(VALVE, episode_s=0.5)
        obs = [env.reset(seed=s)[0]]
        obs += [env.step(a)[0] for a in actions]
        alone.append(np.array(obs))
        env.close()
    venv = gym.make_vec(VALVE, num_envs=2, vectorization_mode=mode, episode_s=0.5)
    try:
        obs = [venv.reset(seed=seeds)[0]]
        for a in actions:
            obs.append(venv.step(np.repeat(a[None, :], 2, axis=0))[0])
    finally:
        venv.close()
    obs = np.array(obs)
    for i in range(2):
        assert np.array_equal(obs[:, i], alone[i])


def test_sync_vector_env_on_the_python_plugin_path():
    """The readable plugin too: copies are built (models compiled) while others are bound."""
    venv = gym.make_vec(VALVE, num_envs=3, vectorization_mode="sync", episode_s=0.2, native_plugin=False)
    try:
        obs, _ = venv.reset(seed=[1, 2, 3])
        for _ in range(5):
            obs, *_ = venv.step(np.full((3, 1), 0.1))
        venv.reset(seed=[4, 5, 6], options={"payload_kg": 0.5})
    finally:
        venv.close()
    assert obs.shape == (3, 6) and np.all(np.isfinite(obs))
