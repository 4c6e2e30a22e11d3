"""Off-line identification on the simulated rig (exo_mj.identify, exo_mj.excitation).

The estimates are compared with the MJCF truth (km.mech, km.hyd).  Three biases are known
and asserted with their sign and size rather than hidden by a wide tolerance:
  * J is low by about 1 % at the paper's 10 ms sample time, a sampled-data effect of the
    held valve command (the pressures follow the oil-column response within each sample);
    at 2 ms it is gone (test_fine_sampling_removes_the_bias);
  * βe is low by about 1 % at 10 ms for the same reason;
  * with the default sensors the Coulomb term comes out low and the viscous one high (the
    smoothing of S(q̇) at velocity reversals lets B·q̇ take part of A·S(q̇)).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from exo_mj import identify
from exo_mj.control.nominal import NominalModel
from exo_mj.excitation import EXCITATIONS, ExcitationSpec
from exo_mj.identify import IdentificationError, load_nominal, run_identify
from exo_mj.model import load_model
from exo_mj.params import ParameterError, SensorParams

IDEAL = SensorParams(encoder_counts_per_rev=2**24, force_noise_nm=0.0, pressure_noise_pa=0.0)


def _rel(entry: dict) -> float:
    return entry["value"] / entry["truth"] - 1.0


@pytest.fixture(scope="module")
def default_run(tmp_path_factory) -> tuple[Path, dict]:
    """The CLI path: default model and sensors, chirp, 20 s, with the Rerun recording."""
    out = tmp_path_factory.mktemp("identify_default")
    parser = argparse.ArgumentParser()
    identify.add_arguments(parser)
    assert identify.main(parser.parse_args(["--out", str(out)])) == 0
    return out, json.loads((out / "nominal.json").read_text())


@pytest.fixture(scope="module")
def ideal_run(tmp_path_factory) -> dict:
    return run_identify(tmp_path_factory.mktemp("identify_ideal"), sensors=IDEAL, rrd=False)


def test_outputs_and_schema(default_run):
    out, nom = default_run
    assert nom["schema"] == identify.SCHEMA
    for key in identify.NOMINAL_KEYS:
        e = nom["estimates"][key]
        assert set(e) == {"value", "ci95", "truth"} and e["ci95"][0] <= e["value"] <= e["ci95"][1]
    result = json.loads((out / "excitation" / "result.json").read_text())
    assert result["status"] == "completed" and result["command"] == "identify"
    assert result["model"]["edits"] == {"interface_stiffness_nm_rad": 0.0}  # human detached
    assert (out / "excitation" / "timeseries.csv").is_file() and (out / "excitation" / "run.rrd").is_file()
    # The excitation stayed clear of the end stops (margin JOINT_MARGIN_RAD), the valve
    # never saturated for long, and the loop tracked its reference to a few centiradians.
    from exo_mj.record import read_timeseries_csv

    ts = read_timeseries_csv(out / "excitation" / "timeseries.csv")
    lo, hi = load_model().q_range_rad
    assert lo + identify.JOINT_MARGIN_RAD < ts["q_rad"].min() and ts["q_rad"].max() < hi - identify.JOINT_MARGIN_RAD
    assert result["metrics"]["valve_saturated_fraction"] < 0.05 and result["metrics"]["track_err_max_rad"] < 0.05


def test_ideal_sensors_recover_the_mechanics(ideal_run):
    est = ideal_run["estimates"]
    # m·g·l_c is set by the slow posture change and sees no sampled-data effect: 0.2 %.
    assert abs(_rel(est["gravity_nm"])) < 2e-3
    # B and A ride on small torques (0.2 and 0.05 N·m); 5 % and 10 % cover the filter's
    # residual smoothing of S(q̇) at velocity reversals, which trades a little A for B.
    assert abs(_rel(est["damping_nms"])) < 0.05
    assert abs(_rel(est["coulomb_nm"])) < 0.10
    # J: the 10 ms sampled-data bias (module docstring), low by 0.5-3 %.
    assert -0.03 < _rel(est["J_kgm2"]) < -0.005
    # βe with the leakages fitted: low by 0.3-2 % (same effect).  The valve's null leakage
    # within 1 %; the cross-piston leakage (2.7 mL/min at most, a small regressor) within 10 %.
    assert -0.02 < _rel(est["bulk_modulus_pa"]) < -0.003
    assert abs(_rel(est["null_leakage_m3_s_pa"])) < 0.01
    assert abs(_rel(est["leakage_m3_s_pa"])) < 0.10


def test_default_sensors_intervals_contain_truth_or_the_known_bias(default_run):
    _, nom = default_run
    est = nom["estimates"]
    for key in ("gravity_nm", "leakage_m3_s_pa"):
        lo, hi = est[key]["ci95"]
        assert lo <= est[key]["truth"] <= hi, key
    # The documented biases (docs/results.md "Identification"): the intervals cover noise only.
    # J and βe sit below the truth (sampled data); with the default encoder and noise the
    # smoothing of S(q̇) trades Coulomb friction for viscous: B high, A low.
    below = {"J_kgm2": (-0.03, -0.005), "bulk_modulus_pa": (-0.03, -0.003), "coulomb_nm": (-0.6, 0.0)}
    for key, (lo_rel, hi_rel) in below.items():
        assert lo_rel < _rel(est[key]) < hi_rel, key
        assert est[key]["ci95"][1] < est[key]["truth"], key
    assert 0.0 < _rel(est["damping_nms"]) < 0.25 and est["damping_nms"]["ci95"][0] > est["damping_nms"]["truth"]


def test_the_papers_leak_free_model_cannot_identify_beta_e(default_run):
    """Leakage flow dwarfs the compression flow: the paper's Eq. 2 row gives nonsense."""
    _, nom = default_run
    var = nom["bulk_modulus_variants"]
    truth = var["paper_eq2"]["truth"]
    assert abs(var["paper_eq2"]["value"]) < 0.05 * truth  # two orders of magnitude off
    # Neglecting only the spool lag (3.7 ms) costs about 10 %, always downwards.
    assert -0.15 < var["leakage_spool_neglected"]["value"] / truth - 1.0 < -0.05
    assert var["leakage_and_spool"]["value"] == nom["estimates"]["bulk_modulus_pa"]["value"]


def test_fine_sampling_removes_the_bias(tmp_path):
    """At 2 ms the held command barely matters: J within 0.3 %, βe within 1.5 %."""
    sens = SensorParams(sample_time_s=0.002, encoder_counts_per_rev=2**24, force_noise_nm=0.0, pressure_noise_pa=0.0)
    est = run_identify(tmp_path, sensors=sens, duration_s=12.0, rrd=False)["estimates"]
    assert abs(_rel(est["J_kgm2"])) < 3e-3
    assert abs(_rel(est["bulk_modulus_pa"])) < 0.015


def test_payload_edit_is_seen(tmp_path, ideal_run):
    nom = run_identify(tmp_path, payload_kg=1.72, sensors=IDEAL, rrd=False)
    km = load_model(payload_kg=1.72, interface_stiffness_nm_rad=0.0)
    est = nom["estimates"]
    assert est["J_kgm2"]["truth"] == km.mech.J_kgm2 and est["gravity_nm"]["truth"] == km.mech.gravity_nm
    assert nom["model"]["edits"]["payload_kg"] == 1.72
    # 1.72 kg at 0.40 m nearly doubles both; the estimates follow within 2 % (J: the
    # sampled-data bias shrinks as the heavier shank lowers the oil-column frequency).
    assert abs(_rel(est["J_kgm2"])) < 0.02 and abs(_rel(est["gravity_nm"])) < 2e-3
    assert est["J_kgm2"]["value"] > 1.8 * ideal_run["estimates"]["J_kgm2"]["value"]
    assert est["gravity_nm"]["value"] > 2.0 * ideal_run["estimates"]["gravity_nm"]["value"]


@pytest.mark.parametrize("kind", [k for k in EXCITATIONS if k != "chirp"])
def test_other_excitations_stay_in_range_and_identify(tmp_path, kind):
    est = run_identify(tmp_path, excitation=kind, sensors=IDEAL, duration_s=12.0, rrd=False)["estimates"]
    # Less acceleration than the chirp: J within 5 %; m·g·l_c within 0.5 %.
    assert abs(_rel(est["J_kgm2"])) < 0.05 and abs(_rel(est["gravity_nm"])) < 5e-3


def test_load_nominal_round_trip(default_run):
    out, nom = default_run
    overrides, prov = load_nominal(out / "nominal.json")
    est = nom["estimates"]
    j = est["J_kgm2"]["value"]
    assert overrides == {
        "inv_inertia_1_kg_m2": 1.0 / j,
        "gravity_1_s2": est["gravity_nm"]["value"] / j,
        "damping_1_s": est["damping_nms"]["value"] / j,
        "coulomb_1_s2": est["coulomb_nm"]["value"] / j,
        "bulk_modulus_pa": est["bulk_modulus_pa"]["value"],
    }
    assert prov["path"] == str((out / "nominal.json").resolve()) and len(prov["sha256"]) == 64
    nm = NominalModel.from_hydraulics(load_model().hyd, **overrides)  # accepted by the controller
    assert math.isclose(1.0 / nm.inv_inertia_1_kg_m2, j)


def _doc(**estimates) -> dict:
    base = {"J_kgm2": 0.29, "gravity_nm": 6.1, "damping_nms": 0.44, "coulomb_nm": 0.05, "bulk_modulus_pa": 7e8}
    base.update(estimates)
    return {"schema": identify.SCHEMA, "estimates": {k: {"value": v} for k, v in base.items() if v is not None}}


@pytest.mark.parametrize(
    "content, expect",
    [
        (None, "not found"),
        ("{not json", "is not JSON"),
        (json.dumps({**_doc(), "schema": "exo_mj.result/1"}), "schema 'exo_mj.result/1'"),
        (json.dumps(_doc(bulk_modulus_pa=None)), "lacks a numeric estimates.bulk_modulus_pa.value"),
        (json.dumps(_doc(J_kgm2="0.3")), "lacks a numeric estimates.J_kgm2.value"),
        (json.dumps(_doc(J_kgm2=0.0)), "estimates.J_kgm2.value = 0.0 kg*m^2 is non-physical; valid range is [0.0001"),
        (json.dumps(_doc(J_kgm2=-0.3)), "J_kgm2.value = -0.3"),
        (json.dumps(_doc(bulk_modulus_pa=-1.0)), "bulk_modulus_pa.value = -1.0 Pa is non-physical"),
        (json.dumps(_doc(gravity_nm=float("nan"))), "gravity_nm.value = nan"),
        (json.dumps(_doc(damping_nms=float("inf"))), "damping_nms.value = inf"),
    ],
)
def test_load_nominal_bad_input(tmp_path, content, expect):
    p = tmp_path / "nominal.json"
    if content is not None:
        p.write_text(content)
    with pytest.raises(ParameterError) as info:
        load_nominal(p)
    msg = str(info.value)
    assert expect in msg and "\n" not in msg


@pytest.mark.parametrize(
    "kwargs, expect",
    [
        ({"excitation": "sine"}, "excitation 'sine' is unknown; valid: chirp, prbs, steps"),
        ({"duration_s": 2.0}, "duration 2 s is out of range; valid range is [4, 3600] s"),
        ({"duration_s": math.nan}, "duration nan s"),
        ({"seed": -1}, "seed -1 must be a whole number >= 0"),
    ],
)
def test_bad_arguments_give_one_line(tmp_path, kwargs, expect):
    with pytest.raises(ParameterError) as info:
        run_identify(tmp_path, rrd=False, **kwargs)
    assert expect in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "nominal.json").exists()


def test_cli_arguments_reject_bad_values(capsys):
    from exo_mj.cli import _Parser

    parser = _Parser(prog="exo-mj identify")
    identify.add_arguments(parser)
    for argv in (
        ["--out", "x", "--duration", "-1"],
        ["--out", "x", "--excitation", "sine"],
        ["--out", "x", "--seed", "a"],
    ):
        with pytest.raises(SystemExit) as info:
            parser.parse_args(argv)
        assert info.value.code == 2
    assert all(line.startswith("exo-mj identify: error:") for line in capsys.readouterr().err.splitlines())


def test_reference_outside_the_joint_range_is_refused(tmp_path, write_model):
    from conftest import default_xml

    xml = default_xml().replace('range="-0.6 1.5"', 'range="-0.6 0.8"')
    with pytest.raises(ParameterError, match=r"outside the allowed band \[-0.5, 0.7\] rad"):
        run_identify(tmp_path, model_path=write_model(xml), rrd=False)


def test_leaving_the_joint_range_keeps_the_partial_data(tmp_path, monkeypatch):
    """A loop with the wrong sign runs away; the run stops at the band edge, data kept."""
    monkeypatch.setattr(identify, "valve_speed_gain_rad_s", lambda hyd: -1.67)
    with pytest.raises(IdentificationError, match=r"excitation run failed: excitation left the allowed joint band"):
        run_identify(tmp_path, rrd=False)
    result = json.loads((tmp_path / "excitation" / "result.json").read_text())
    assert result["status"] == "failed" and "left the allowed joint band" in result["message"]
    rows = np.loadtxt(tmp_path / "excitation" / "timeseries.csv", delimiter=",", skiprows=1, ndmin=2)
    assert 1 < rows.shape[0] < 2001 and not (tmp_path / "nominal.json").exists()


def test_excitation_spec_reference_is_smooth_and_bounded():
    t = np.arange(2001) * 0.01
    for kind in EXCITATIONS:
        spec = ExcitationSpec(kind=kind, duration_s=20.0)
        q, qd = spec.reference(t)
        assert abs(q[0] - spec.center_rad) < 5e-3 and abs(q[-1] - spec.center_rad) < 0.02, kind
        # The zero-phase smoothing of the slewed levels overshoots a corner by a few per cent.
        assert np.all(np.abs(q - spec.center_rad) <= 1.05 * spec.amplitude_rad), kind
        # The slew limit (and the chirp's amplitude law) keep the speed near v_max.
        assert np.max(np.abs(qd)) < 1.3 * spec.max_speed_rad_s, kind
