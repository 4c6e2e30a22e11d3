"""Hydraulics bound per MjData: several simulations stepped side by side in one process.

Each MjData keeps all of its hydraulic state in ``d.act`` and in the plugin bound to it, so
MjData of the same or of different models, stepped in any interleaving, must each give the
trajectory they give alone — bit for bit (no tolerance: the same operations on the same
numbers), on the Python and on the native plugin path.
"""

from __future__ import annotations

import contextlib

import mujoco
import numpy as np
import pytest

from exo_mj import hydraulics as hy
from exo_mj import jit
from exo_mj.control import make_controller
from exo_mj.experiments import human_motion
from exo_mj.model import load_model, make_plugin
from exo_mj.plant import Plant, PlantTruth
from exo_mj.sim import initial_state, simulate

PATHS = [False, pytest.param(True, marks=pytest.mark.skipif(not jit.numba_available(), reason="numba not installed"))]


@pytest.fixture(scope="module")
def models():
    """Two different plants: the default; 1.2 kg of payload, a lower supply pressure and a wider laminar region."""
    a = load_model()
    b = load_model(payload_kg=1.2, hyd_overrides={"hyd_supply_pressure_pa": 4.0e6, "hyd_laminar_dp_pa": 8e4})
    assert a.hyd != b.hyd and a.mech.payload_kg != b.mech.payload_kg
    return a, b


def _start(km, d, q0: float, u: float) -> None:
    initial_state(km, d, q0, q0 + 0.05)
    d.ctrl[km.plugin_ids.cylinder] = u


def _state(d) -> np.ndarray:
    return np.concatenate([d.qpos, d.qvel, d.act, d.actuator_force])


# (model index, knee angle [rad], valve command): four data, two of each model
CASES = ((0, 0.3, 0.15), (1, 0.5, -0.2), (0, 0.6, -0.1), (1, 0.2, 0.25))


@pytest.mark.parametrize("fast", PATHS)
def test_interleaved_mjdata_match_each_alone(models, fast):
    """Four MjData of two models, stepped in an irregular interleaving, each equal to a run alone."""
    n_steps = 1200
    alone = []
    for mi, q0, u in CASES:
        km = models[mi]
        d = mujoco.MjData(km.model)
        _start(km, d, q0, u)
        with km.plugin(d, fast=fast):
            mujoco.mj_step(km.model, d, nstep=n_steps)
        alone.append(_state(d))

    datas = [mujoco.MjData(models[mi].model) for mi, _, _ in CASES]
    for (mi, q0, u), d in zip(CASES, datas):
        _start(models[mi], d, q0, u)
    done = [0] * len(CASES)
    chunks = [1, 7, 3, 40, 1, 13]  # steps per turn, cycled: no two data advance in lockstep
    with contextlib.ExitStack() as stack:
        for (mi, _, _), d in zip(CASES, datas):
            stack.enter_context(models[mi].plugin(d, fast=fast))
        assert hy.HydraulicPlugin.bound_count() == len(CASES)
        turn = 0
        while min(done) < n_steps:
            for i, ((mi, _, _), d) in enumerate(zip(CASES, datas)):
                n = min(chunks[(turn + i) % len(chunks)], n_steps - done[i])
                if n:
                    mujoco.mj_step(models[mi].model, d, nstep=n)
                    done[i] += n
            turn += 1
    assert hy.HydraulicPlugin.bound_count() == 0 and mujoco.get_mjcb_act_dyn() is None
    for i, d in enumerate(datas):
        assert np.array_equal(_state(d), alone[i]), f"MjData {i} differs from its run alone"
    assert np.ptp([s[2] for s in alone]) > 0.0  # the four runs are genuinely different


@pytest.mark.parametrize("fast", PATHS)
def test_two_closed_loops_side_by_side_match_simulate(models, fast):
    """Two plants (different models, seeds and controllers) sampled alternately through the
    Plant interface equal exo_mj.sim.simulate of each, every column of every sample."""
    duration = 1.0
    runs = [(models[0], "c3", 3), (models[1], "c1", 8)]
    want = []
    for km, low, seed in runs:
        res = simulate(
            km,
            make_controller("farc", low, km.hyd),
            human_motion(seed, duration),
            duration_s=duration,
            seed=seed,
            record_poses=False,
            native_plugin=fast,
            settle_s=0.0,  # the loop below starts at t = 0 without the settling pre-roll
        )
        assert res.status == "completed", res.message
        want.append(res.trajectory)
    n = want[0].n
    plants = [Plant(km, native_plugin=fast) for km, _, _ in runs]
    ctrls = [make_controller("farc", low, km.hyd) for km, low, _ in runs]
    got = [[], []]
    with plants[0], plants[1]:
        for p, (_, _, seed) in zip(plants, runs):
            p.reset(human_motion(seed, duration), n, seed=seed)
        for k in range(n):
            for i, p in enumerate(plants):
                meas = p.measure()
                if k == 0:
                    ctrls[i].reset(meas)
                p.hold(ctrls[i].update(meas))
                got[i].append(p.truth())
                p.advance()
    for i in range(2):
        for j, name in enumerate(PlantTruth._fields):
            col = np.array([row[j] for row in got[i]])
            assert np.array_equal(col, want[i][name]), f"run {i}, column {name}"


@pytest.mark.parametrize("fast", PATHS)
def test_loading_a_model_while_plugins_are_bound(models, fast):
    """exo_mj.model loads (compiles) models while plugins are bound, on both paths, without
    disturbing the bound data: its trajectory equals one without the load in between."""
    km = models[0]
    ref, d = mujoco.MjData(km.model), mujoco.MjData(km.model)
    for x in (ref, d):
        _start(km, x, 0.4, 0.1)
    with km.plugin(ref, fast=fast):
        mujoco.mj_step(km.model, ref, nstep=400)
    with km.plugin(d, fast=fast) as plugin:
        mujoco.mj_step(km.model, d, nstep=200)
        other = load_model(payload_kg=0.3)
        mujoco.mj_step(km.model, d, nstep=200)
        assert plugin.foreign_calls == 0
    assert other.mech.payload_kg == 0.3
    assert np.array_equal(_state(d), _state(ref))


@pytest.mark.skipif(not jit.numba_available(), reason="numba not installed")
def test_native_slot_table_full_is_refused_cleanly(models, monkeypatch):
    """More MjData than the native context table holds: the next plugin is refused with the
    capacity in the message, and nothing stays bound."""
    from exo_mj import fastpath

    km = models[0]
    monkeypatch.setattr(fastpath, "N_SLOTS", 2)  # the Python side's view of the capacity
    datas = [mujoco.MjData(km.model) for _ in range(3)]
    with km.plugin(datas[0], fast=True), km.plugin(datas[1], fast=True):
        with pytest.raises(RuntimeError, match="at most 2 MjData"):
            with km.plugin(datas[2], fast=True):
                pass
        assert hy.HydraulicPlugin.bound_count() == 2
    assert hy.HydraulicPlugin.bound_count() == 0 and mujoco.get_mjcb_act_dyn() is None


@pytest.mark.parametrize("fast", PATHS)
def test_timestep_edited_while_bound_is_refused(models, fast):
    """The plugin integrates the pressures with the step it was made for and MuJoCo adds dt·act_dot
    with the model's: editing opt.timestep inside the 'with' would scale every pressure increment by
    the ratio of the two steps, so leaving the block says so instead of returning wrong pressures."""
    km = load_model()
    d = mujoco.MjData(km.model)
    _start(km, d, 0.3, 0.1)
    dt = km.model.opt.timestep
    with pytest.raises(RuntimeError, match="timestep changed"):
        with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=fast):
            mujoco.mj_step(km.model, d, nstep=4)
            km.model.opt.timestep = dt / 2
            mujoco.mj_step(km.model, d, nstep=4)
    km.model.opt.timestep = dt
    assert hy.HydraulicPlugin.bound_count() == 0  # the plugin is unbound all the same


def test_step_inertia_does_not_depend_on_the_state_of_the_data():
    """The knee's M (+ dt·B) that the kick divides by is constant in exact arithmetic but rounds
    differently at other angles: it is built at qpos0, so a plugin made on a data at any state
    gives the same bits (a sweep worker's reused MjData must not change a run's result), and
    the data's own state and kinematics are left as they were."""
    km = load_model()
    values = set()
    for q in (0.0, 0.3, 1.1, -0.4):
        d = mujoco.MjData(km.model)
        initial_state(km, d, q, q + 0.05)
        before = (d.qpos.copy(), d.xpos.copy())
        values.add(make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=False).step_inertia_kgm2)
        assert np.array_equal(d.qpos, before[0]) and np.array_equal(d.xpos, before[1])
    assert len(values) == 1
