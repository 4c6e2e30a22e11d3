"""The human with impedance (limb inertia + muscle toward the intent) beside the motion source."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from conftest import default_xml

from exo_mj.cli import main
from exo_mj.experiments import build_experiment, configure
from exo_mj.human import MOTION_SOURCE_ARMATURE_KGM2, PointToPoint
from exo_mj.metrics import run_metrics
from exo_mj.model import load_model
from exo_mj.params import ParameterError
from exo_mj.plant import Plant
from exo_mj.sim import simulate
from exo_mj.sweep.config import parse_sweep


def _muscle(xml: str, kp: float, kv: float) -> str:
    new, n = re.subn(r'(<intvelocity name="human_muscle"[^>]*?)kp="[^"]*" kv="[^"]*"', rf'\1kp="{kp}" kv="{kv}"', xml)
    assert n == 1
    return new


def _nrms(cfg, model_path=None) -> float:
    km, ctrl, human = build_experiment(cfg, model_path=model_path)
    res = simulate(km, ctrl, human, duration_s=cfg.duration_s, seed=cfg.seed, record_poses=False)
    assert res.status == "completed", res.message
    return run_metrics(res.trajectory, km.hyd.valve_limit)["f_hm_nrms"]


def test_motion_model_is_the_model_without_a_muscle(write_model):
    """The default (motion) human is bit for bit the model as it was before the muscle: the
    same MJCF with the muscle deleted and the limb's armature at the motion source's 1e6."""
    xml = default_xml()
    old, n = re.subn(r"\s*<intvelocity name=\"human_muscle\"[^>]*/>", "", xml)
    old, m = re.subn(
        r'(<joint name="human_knee"[^>]*armature=")[^"]*(")', rf"\g<1>{MOTION_SOURCE_ARMATURE_KGM2:g}\2", old
    )
    assert n == m == 1
    cfg = configure("set3", duration_s=1.0)
    runs = []
    for path in (None, write_model(old)):
        km, ctrl, human = build_experiment(cfg, model_path=path)
        assert km.human is None
        runs.append(simulate(km, ctrl, human, duration_s=1.0, record_poses=False).trajectory)
    for col in runs[0].columns:
        np.testing.assert_array_equal(runs[0][col], runs[1][col], err_msg=col)


def test_stiff_muscle_reproduces_the_motion_source(write_model):
    """With a muscle 500× stiffer than the interface (K_h = 2e4 N·m/rad, critically damped on
    the 0.09 kg·m² limb) the limb sits on the intent to within F_hm/K_h, so the interface
    deflection and the index change by about K/K_h = 0.2 %; 1 % leaves room for the limb's
    inertial lag and for the force loop's different path, and is 5–10× below what the default
    (soft) muscle changes."""
    kp = 2e4
    path = write_model(_muscle(default_xml(), kp, 2 * math.sqrt(kp * 0.09)))
    motion = _nrms(configure("set3", duration_s=5.0), path)
    stiff = _nrms(configure("set3", duration_s=5.0, human_model="impedance"), path)
    assert stiff == pytest.approx(motion, rel=0.01)


def test_detached_limb_tracks_a_ramp_without_lag():
    """Damping is about the intent's velocity (the set point leads by B_h/K_h): on a constant-
    speed cruise the detached limb (no interface spring) sits on the intent within 1e-4 rad,
    where damping about zero velocity would lag by B_h·v/K_h (= 0.01 rad at 0.3 rad/s); at the
    start the limb is at rest on the intent."""
    km = load_model(interface_stiffness_nm_rad=0.0, human_model="impedance")
    h = km.human
    assert h is not None and h.lead_s > 0
    motion = PointToPoint(waypoints_rad=(0.0, 1.0), v_max_rad_s=0.3, a_max_rad_s2=0.6, dwell_s=0.5)
    n = 400
    t = np.arange(n) * 0.01
    qh, vh = motion(t)
    limb = np.empty(n)
    with Plant(km) as plant:
        plant.reset(motion, n)
        for k in range(n):
            plant.measure()
            plant.hold(0.0)
            limb[k] = plant.truth().qh_rad
            plant.advance()
    cruise = np.abs(vh - 0.3) < 1e-12
    # the limb's own transient after the acceleration step (J_h·a/K_h ≈ 2 mrad) decays as
    # exp(−ζω_n·t), ζω_n ≈ 5/s: 1.5 s after the cruise starts (t = 1 s) it is below 1e-6 rad
    cruise[: int(2.5 / 0.01)] = False
    assert cruise.sum() > 50
    assert np.max(np.abs(limb[cruise] - qh[cruise])) < 1e-4 < h.lead_s * 0.3 / 10
    assert limb[0] == qh[0]


def test_impedance_human_changes_the_index_and_records_itself(tmp_path, capsys):
    """`run --human-model impedance`: result.json config names the human model, the plant block
    the limb's impedance (the model's kp, kv, armature); the soft default muscle moves the
    index (it is a different experiment), an unknown name is one line and exit 2."""
    out = tmp_path / "imp"
    args = ["run", "--experiment", "set3", "--duration", "2", "--no-rrd"]
    assert main([*args, "--human-model", "impedance", "--out", str(out)]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["config"]["human_model"] == "impedance"
    km = load_model(human_model="impedance")
    assert res["plant"]["human"]["stiffness_nm_rad"] == float(km.model.actuator_gainprm[km.human.actuator, 0])
    assert res["plant"]["human"]["inertia_kgm2"] == float(km.model.dof_armature[km.human_dof])
    assert main([*args, "--out", str(tmp_path / "mot")]) == 0
    mot = json.loads((tmp_path / "mot" / "result.json").read_text())
    assert mot["config"]["human_model"] == "motion" and mot["plant"]["human"] == {"model": "motion"}
    assert res["metrics"]["f_hm_nrms"] != mot["metrics"]["f_hm_nrms"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main([*args, "--human-model", "spring", "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_impedance_needs_a_valid_muscle(write_model):
    """A model without the muscle, or with a muscle of kp = 0, is refused for the impedance
    human (one-line error naming the actuator) and still loads as a motion source."""
    no_muscle = write_model(re.sub(r"\s*<intvelocity name=\"human_muscle\"[^>]*/>", "", default_xml()))
    with pytest.raises(ParameterError, match="human_muscle"):
        load_model(no_muscle, human_model="impedance")
    assert load_model(no_muscle).human is None
    with pytest.raises(ParameterError, match="kp"):
        load_model(write_model(_muscle(default_xml(), 0.0, 0.5)), human_model="impedance")
    with pytest.raises(ParameterError, match="valid: motion, impedance"):
        configure("set3", human_model="spring")


def test_sweep_human_model_keeps_motion_run_ids():
    """A sweep's runs carry the human model; the default (motion) leaves run ids as they were,
    so existing results.csv files resume; impedance runs get their own ids and column."""
    doc = {"sweep": {"experiment": "set3", "duration_s": 1.0}, "grid": {"low": ["c1", "c3"]}}
    motion = parse_sweep(doc).runs("sha")
    imp_cfg = parse_sweep({**doc, "sweep": {**doc["sweep"], "human_model": "impedance"}})
    imp = imp_cfg.runs("sha")
    assert "human_model" not in motion[0].params() and motion[0].human_model == "motion"
    assert [r.human_model for r in imp] == ["impedance"] * 2
    assert {r.run_id for r in motion}.isdisjoint(r.run_id for r in imp)
    assert "human_model" in imp_cfg.extra_names()
    with pytest.raises(ParameterError, match="human_model"):
        parse_sweep({**doc, "sweep": {**doc["sweep"], "human_model": "spring"}})


def test_sweep_impedance_run_equals_exo_mj_run(tmp_path):
    """A sweep run with human_model = "impedance" (as `sweep --human-model impedance` sets it)
    is exactly `exo-mj run --human-model impedance` with the same settings."""
    from exo_mj.cli import _sweep_human_model
    from exo_mj.runner import RerunSink, run_experiment
    from exo_mj.sweep.worker import run_one

    cfg = _sweep_human_model(parse_sweep({"sweep": {"experiment": "set3", "duration_s": 0.5}}), "impedance")
    (spec,) = cfg.runs(load_model().sha256)
    row = run_one(spec)
    ref = run_experiment(
        configure("set3", duration_s=0.5, human_model="impedance"), out_dir=tmp_path, sink=RerunSink(enabled=False)
    )
    assert row["status"] == "completed", row["error"]
    assert row["f_hm_nrms"] == ref["metrics"]["f_hm_nrms"] and row["f_hm_rms"] == ref["metrics"]["f_hm_rms"]
    assert _sweep_human_model(cfg, None) is cfg


def test_impedance_human_is_the_same_on_both_plugins():
    """The muscle is a built-in MuJoCo actuator beside the hydraulic plugin: the native and the
    Python plugin give the same impedance-human run, bit for bit."""
    cfg = configure("set3", duration_s=0.3, human_model="impedance")
    runs = []
    for native in (True, False):
        km, ctrl, human = build_experiment(cfg)
        res = simulate(km, ctrl, human, duration_s=0.3, record_poses=False, native_plugin=native)
        runs.append(res.trajectory)
    for col in runs[0].columns:
        np.testing.assert_array_equal(runs[0][col], runs[1][col], err_msg=col)
