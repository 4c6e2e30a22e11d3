"""The Plant as a sampled system: reset, measure, hold, truth, advance, poses, usage errors."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import default_xml, set_numeric

from exo_mj.experiments import human_motion
from exo_mj.human import Hold
from exo_mj.hydraulics import cylinder_torque_nm
from exo_mj.model import load_model
from exo_mj.params import ParameterError
from exo_mj.plant import Plant, PlantTruth, SimulationDiverged
from exo_mj.trajectory import CORE_COLUMNS


def _commands(k: int) -> float:
    """A valve command that moves the knee both ways and saturates at times (|u| up to 1.5)."""
    return 1.5 * math.sin(0.07 * k) ** 3


def _run(plant: Plant, n: int) -> list[tuple]:
    out = []
    for k in range(n):
        meas = plant.measure()
        plant.hold(_commands(k))
        out.append((meas, plant.truth()))
        plant.advance()
    return out


@pytest.fixture(scope="module")
def km():
    return load_model()


def test_reset_gives_the_same_run_twice(km):
    """Two resets with the same seed give the same measurements and truths to the last bit
    (tolerance 0: the plant is deterministic and reset rebuilds all its state); another seed
    changes the noisy readings only, not the first sample's ground truth."""
    human = human_motion(2, 1.0)
    with Plant(km, delay_samples=1) as plant:
        plant.reset(human, 100, seed=4)
        first = _run(plant, 100)
        plant.reset(human, 100, seed=4)
        again = _run(plant, 100)
        plant.reset(human, 100, seed=5)
        other = _run(plant, 1)
    assert first == again
    assert other[0][1] == first[0][1] and other[0][0] != first[0][0]


def test_initial_state_is_a_static_hold(km):
    """After reset the knee is at rest at q0, the human at q_h(0), valve and spool closed, and
    the chamber pressures make the cylinder balance gravity and the human spring:
    τ_cyl + K·(q_h − q) − m·g·l_c·sin q = 0, to 1e-9 N·m (round-off of torques of ~10 N·m)."""
    with Plant(km) as plant:
        plant.reset(Hold(0.7), 10, q0_rad=0.5)
        tr = plant.truth()
    assert (tr.t_s, tr.q_rad, tr.qdot_rad_s, tr.qh_rad, tr.u, tr.xv) == (0.0, 0.5, 0.0, 0.7, 0.0, 0.0)
    assert tr.f_hm == km.mech.interface_stiffness_nm_rad * (0.7 - 0.5)
    assert abs(tr.tau_cyl_nm + tr.f_hm - km.mech.gravity_nm * math.sin(0.5)) < 1e-9


def test_truth_matches_mjdata(km):
    """Mid-run, truth() reads the MjData of the current sample: knee and human joints, the
    actuator's activations [P1, P2, x_v] and control, the HMI tendon's deflection times K
    (MuJoCo's own sensor, 1e-12 relative) and τ_cyl = −h·(A1·P1 − A2·P2) (exact: same formula)."""
    with Plant(km) as plant:
        plant.reset(human_motion(1, 1.0), 100)
        _run(plant, 37)
        plant.measure()
        plant.hold(0.3)
        tr = plant.truth()
        d = plant._data  # white-box: the test reads the MjData the plant hides
        a = km.plugin_ids.act_adr
        assert tr.q_rad == d.qpos[km.knee_qpos] and tr.qdot_rad_s == d.qvel[km.knee_dof]
        assert tr.qh_rad == d.qpos[km.human_qpos]
        assert (tr.p1_pa, tr.p2_pa, tr.xv) == tuple(d.act[a : a + 3])
        assert tr.u == d.ctrl[km.plugin_ids.cylinder] == 0.3
        assert tr.t_s == 37 * plant.sample_time_s
        mujoco.mj_forward(km.model, d)  # sensors of the current state
        deflection = d.sensordata[km.sensor_adr["hmi_deflection"]]
        assert tr.f_hm == pytest.approx(km.mech.interface_stiffness_nm_rad * deflection, rel=1e-12)
        assert tr.tau_cyl_nm == cylinder_torque_nm(tr.p1_pa, tr.p2_pa, km.hyd)
    assert PlantTruth._fields[: len(CORE_COLUMNS) - 1] == CORE_COLUMNS[:-1]  # q_ref_rad is the controller's


def test_closed_valve_without_leakage_holds_still(write_model):
    """No leakage and the valve closed: no oil flows, so from the static hold nothing moves.
    After 1 s (400 physics steps) the knee is within 1e-9 rad of q0 and the pressures within
    1e-9 relative of their start (round-off of the torque balance, ~1e-16 relative, grows by
    the oil column's stiffness; observed ≤ 2e-12 rad)."""
    xml = set_numeric(default_xml(), "hyd_leakage_m3_s_pa", "0")
    xml = set_numeric(xml, "valve_internal_leakage_m3_s", "0")
    km = load_model(write_model(xml))
    for q0, qh0 in ((0.0, 0.0), (1.0, 1.0), (0.5, 0.7)):
        with Plant(km) as plant:
            plant.reset(Hold(qh0), 100, q0_rad=q0)
            start = plant.truth()
            for _ in range(100):
                plant.measure()
                plant.hold(0.0)
                plant.advance()
            end = plant.truth()
        assert abs(end.q_rad - q0) < 1e-9 and abs(end.qdot_rad_s) < 1e-7
        assert end.p1_pa == pytest.approx(start.p1_pa, rel=1e-9)
        assert end.p2_pa == pytest.approx(start.p2_pa, rel=1e-9)
        assert end.xv == 0.0


def test_human_follows_the_intent_at_the_samples(km):
    """measure() places the human limb exactly on q_h(t_k) with velocity
    (q_h(t_(k+1)) − q_h(t_k))/ts; a sample later MuJoCo has carried it to within 1e-8 rad of
    q_h(t_(k+1)) (the HMI spring barely moves the heavy limb during 10 ms; observed 1e-9)."""
    human = human_motion(3, 1.0)
    with Plant(km) as plant:
        ts = plant.sample_time_s
        qh = human(np.arange(101) * ts)[0]
        plant.reset(human, 100)
        d = plant._data  # white-box
        for k in range(100):
            plant.measure()
            assert d.qpos[km.human_qpos] == qh[k]
            assert d.qvel[km.human_dof] == (qh[k + 1] - qh[k]) / ts
            plant.hold(_commands(k))
            plant.advance()
            assert abs(d.qpos[km.human_qpos] - qh[k + 1]) < 1e-8


def test_hold_saturates_and_delays_the_command(km):
    """u is clipped to ±valve_limit, and with delay_samples = 2 the command held at t_k acts
    from t_(k+2), zeros before; truth().u is what acts."""
    lim = km.hyd.valve_limit
    held = [0.5 * lim, 3.0 * lim, -4.0 * lim, 0.1 * lim, 0.0]
    with Plant(km, delay_samples=2) as plant:
        plant.reset(Hold(0.4), 10)
        acting = []
        for u in held:
            plant.measure()
            plant.hold(u)
            acting.append(plant.truth().u)
            plant.advance()
    assert acting == [0.0, 0.0, 0.5 * lim, lim, -lim]


def test_nonfinite_command_and_divergence_raise(write_model):
    """A non-finite command is refused before it acts; a pressure above hyd_max_pressure_pa
    (a 5000 N·m/rad spring pressing 1 rad against a closed valve) stops advance() with the
    time and the state."""
    km = load_model()
    with Plant(km) as plant:
        plant.reset(Hold(0.4), 10)
        plant.measure()
        with pytest.raises(SimulationDiverged, match=r"u = nan at t = 0\.0000 s"):
            plant.hold(math.nan)
    xml = set_numeric(default_xml(), "hyd_max_pressure_pa", "4.7e6")
    km = load_model(write_model(xml), interface_stiffness_nm_rad=5000.0)
    with Plant(km) as plant:
        plant.reset(Hold(1.0), 10, q0_rad=0.0)
        plant.measure()
        plant.hold(0.0)
        with pytest.raises(SimulationDiverged, match=r"diverged at t = 0\.0100 s: .*P1 = "):
            plant.advance()


def test_poses_are_the_named_bodies_and_sites(km):
    """poses_into copies the world poses of body_names/site_names (the 3D view's bodies and
    the cylinder ends) from MuJoCo's kinematics: at reset, those of the initial state."""
    with Plant(km) as plant:
        plant.reset(Hold(0.3), 10)
        bpos, bquat = np.zeros((len(plant.body_names), 3)), np.zeros((len(plant.body_names), 4))
        spos = np.zeros((len(plant.site_names), 3))
        plant.poses_into(bpos, bquat, spos)
        d = plant._data  # white-box
        for i, name in enumerate(plant.body_names):
            np.testing.assert_array_equal(bpos[i], d.body(name).xpos)
            np.testing.assert_array_equal(bquat[i], d.body(name).xquat)
        for i, name in enumerate(plant.site_names):
            np.testing.assert_array_equal(spos[i], d.site(name).xpos)
    assert "shank" in plant.body_names and "cyl_rod" in plant.site_names


def test_usage_errors_name_the_problem(km):
    """Outside 'with', before reset, past the horizon and with bad arguments the plant says
    what is wrong; leaving 'with' uninstalls the plugin, so another plant can enter."""
    plant = Plant(km)
    with pytest.raises(RuntimeError, match="inside 'with plant:'"):
        plant.reset(Hold(0.0), 10)
    with plant:
        with pytest.raises(RuntimeError, match="reset must be called"):
            plant.measure()
        with pytest.raises(ParameterError, match="n_samples"):
            plant.reset(Hold(0.0), 0)
        with pytest.raises(ParameterError, match="non-finite"):
            plant.reset(lambda t: (np.full_like(t, np.nan), np.zeros_like(t)), 10)
        plant.reset(Hold(0.0), 1)
        plant.measure()
        plant.hold(0.0)
        plant.advance()
        with pytest.raises(IndexError, match="past the 1 samples"):
            plant.measure()
    with pytest.raises(RuntimeError, match="inside 'with plant:'"):
        plant.measure()
    with Plant(km) as again:
        again.reset(Hold(0.0), 1)
        assert again.truth().q_rad == 0.0
    with pytest.raises(ParameterError, match="delay_samples"):
        Plant(km, delay_samples=-1)
    with pytest.raises(ParameterError, match="native_plugin"):
        Plant(km, native_plugin="yes")
