"""Controller protocol, factory, reset/determinism, configuration records, the user example."""

import json
import math
from dataclasses import fields

import numpy as np
import pytest

from exo_mj.control import (
    DIAGNOSTIC_NAMES,
    AdmittanceController,
    ARCMotionLoop,
    CascadeController,
    Controller,
    ForceLoop,
    NominalModel,
    PIDFeedforwardLoop,
    ReferenceFilter,
    TrackingController,
    make_controller,
)
from exo_mj.control.reduced_order import paper_hydraulics
from exo_mj.measurement import Measurement
from exo_mj.model import load_model
from exo_mj.params import ParameterError

PLANT = load_model().hyd  #: the default model's hydraulics, the base of paper_hydraulics

HYD = paper_hydraulics(PLANT)
NOMINAL = NominalModel.from_hydraulics(HYD)


def _ref(t):
    return 0.1 * math.sin(t), 0.1 * math.cos(t)


def _all_controllers():
    ctrls = {f"{h}+{lo}": make_controller(h, lo, HYD) for h in ("fdrc", "farc") for lo in ("c1", "c2", "c3")}
    ctrls.update({f"track+{lo}": make_controller(None, lo, HYD, reference=_ref) for lo in ("c1", "c2", "c3")})
    ctrls["admittance"] = AdmittanceController(PIDFeedforwardLoop(NOMINAL))
    return ctrls


def _measurements(seed, n=300):
    """A noisy, seeded measurement stream that drives the valve into saturation now and then."""
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.normal(0.0, 0.01, n))
    return [
        Measurement(
            0.01 * k, q[k], rng.normal(0.0, 0.3), rng.normal(0.0, 8.0), rng.uniform(0.5e6, 4e6), rng.uniform(0.5e6, 4e6)
        )
        for k in range(n)
    ]


@pytest.mark.parametrize("name", sorted(_all_controllers()))
def test_protocol_diagnostics_and_config(name):
    ctrl = _all_controllers()[name]
    assert isinstance(ctrl, Controller)
    meas = _measurements(0, 50)
    before = ctrl.diagnostics()
    assert tuple(before) == ctrl.diagnostic_names and all(math.isnan(v) for v in before.values())
    ctrl.reset(meas[0])
    for m in meas:
        u = ctrl.update(m)
        d = ctrl.diagnostics()
        assert tuple(d) == ctrl.diagnostic_names
        assert abs(u) <= HYD.valve_limit and d["u"] == u
        assert d["u"] == min(max(d["u_raw"], -1.0), 1.0)
    json.dumps(ctrl.config_dict())


def test_saturation_is_exercised_and_reported():
    # The random stream must actually saturate, or the clip checks above prove nothing.
    ctrl = make_controller("farc", "c3", HYD)
    meas = _measurements(1)
    ctrl.reset(meas[0])
    raw = []
    for m in meas:
        ctrl.update(m)
        raw.append(ctrl.diagnostics()["u_raw"])
    assert max(np.abs(raw)) > HYD.valve_limit


def test_missing_loops_report_nan():
    ctrl = make_controller(None, "c1", HYD, reference=_ref)
    m = _measurements(2, 1)[0]
    ctrl.reset(m)
    ctrl.update(m)
    d = ctrl.diagnostics()
    for k in ("x1", "z1", "alpha1", "theta_hat_1", "theta_hat_2", "theta_hat_e"):
        assert math.isnan(d[k])
    assert (d["x2d"], d["x2d_dot"]) == _ref(0.0)
    assert set(DIAGNOSTIC_NAMES) == set(d)


@pytest.mark.parametrize("name", sorted(_all_controllers()))
def test_reset_restores_initial_state_and_runs_are_deterministic(name):
    # Bit-for-bit: the same measurements after reset give identical commands and diagnostics.
    ctrl = _all_controllers()[name]
    meas = _measurements(3)
    ctrl.reset(meas[0])
    initial = ctrl.state
    first = [(ctrl.update(m), ctrl.diagnostics()) for m in meas]
    if name not in ("track+c1", "track+c2"):  # these two have no changing state by design
        assert ctrl.state != initial
    ctrl.reset(meas[0])
    assert ctrl.state == initial
    second = [(ctrl.update(m), ctrl.diagnostics()) for m in meas]
    assert json.dumps(first) == json.dumps(second)  # NaN-safe exact comparison


def test_update_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        make_controller("farc", "c1", HYD).update(_measurements(4, 1)[0])


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match=r"'farc', 'fdrc'"):
        make_controller("arc", "c1", HYD)
    with pytest.raises(ValueError, match=r"'c1', 'c2', 'c3'"):
        make_controller("farc", "c4", HYD)
    with pytest.raises(ValueError, match="valid: .*k1_per_s"):
        make_controller("farc", "c3", HYD, k1=20.0)
    with pytest.raises(ValueError, match="fixed by the controller name"):
        make_controller("fdrc", "c1", HYD, gamma_theta2_per_s2=60.0)
    with pytest.raises(ValueError, match="fixed by the controller name"):
        make_controller("farc", "c2", HYD, gamma2_per_s2=200.0)
    with pytest.raises(ValueError, match="reference"):
        make_controller(None, "c1", HYD)
    with pytest.raises(ValueError, match="unknown override"):
        make_controller(None, "c1", HYD, reference=_ref, k1_per_s=20.0)  # no force loop


def test_factory_builds_the_paper_variants_and_routes_overrides():
    fdrc = make_controller("fdrc", "c2", HYD)
    assert isinstance(fdrc, CascadeController)
    assert (fdrc.force_loop.gamma_theta1_per_rad2_s2, fdrc.force_loop.gamma_theta2_per_s2) == (0.0, 0.0)
    assert fdrc.motion_loop.gamma2_per_s2 == 0.0
    farc = make_controller("farc", "c3", HYD, stiffness_nm_rad=40.0, k2_per_s=25.0, sample_time_s=0.005)
    assert farc.force_loop.gamma_theta2_per_s2 == 60.0 and farc.motion_loop.gamma2_per_s2 == 25.0
    assert farc.motion_loop.nominal.stiffness_nm_rad == 40.0 == farc.force_loop.nominal.stiffness_nm_rad
    assert farc.motion_loop.k2_per_s == 25.0
    assert {farc.force_loop.sample_time_s, farc.reference_filter.sample_time_s, farc.motion_loop.sample_time_s} == {
        0.005
    }
    assert isinstance(make_controller("farc", "c1", HYD).motion_loop, PIDFeedforwardLoop)
    assert isinstance(make_controller(None, "c3", HYD, reference=_ref), TrackingController)


def test_override_names_are_unambiguous():
    # make_controller routes overrides by field name; only sample_time_s may be shared.
    seen = {}
    for cls in (NominalModel, ForceLoop, ReferenceFilter, PIDFeedforwardLoop, ARCMotionLoop):
        for f in fields(cls):
            if f.init and f.name not in ("nominal", "sample_time_s"):
                assert f.name not in seen, f"{f.name} in both {seen.get(f.name)} and {cls.__name__}"
                seen[f.name] = cls.__name__


def test_cascade_rejects_inconsistent_components():
    with pytest.raises(ParameterError, match="sample_time_s"):
        CascadeController(ForceLoop(NOMINAL), ReferenceFilter(sample_time_s=0.005), ARCMotionLoop(NOMINAL))


def test_config_dict_records_the_configuration():
    cfg = make_controller("farc", "c3", HYD).config_dict()
    assert cfg["nominal"]["stiffness_nm_rad"] == 45.0
    assert cfg["force_loop"]["gamma_theta2_per_s2"] == 60.0
    assert cfg["force_loop"]["x1d"].endswith("zero_x1d")
    assert cfg["motion_loop"]["type"] == "ARCMotionLoop"
    assert cfg["motion_loop"]["theta_e_max_rad_s3"] == pytest.approx(0.6 / NOMINAL.phi2_s2(0.0))


def test_admittance_example_steady_velocity():
    # M·ẍ2d + B·ẋ2d = f: under a constant 1 N·m the reference velocity settles at f/B = 0.2 rad/s.
    # Semi-implicit Euler has the exact steady state; 3 s = 30 time constants M/B → 1e-9.
    ctrl = AdmittanceController(PIDFeedforwardLoop(NOMINAL))
    m = Measurement(0.0, 0.0, 0.0, 1.0, 2.3e6, 2.3e6)
    ctrl.reset(m)
    for _ in range(300):
        ctrl.update(m)
    assert ctrl.diagnostics()["x2d_dot"] == pytest.approx(0.2, abs=1e-9)
    with pytest.raises(ParameterError, match="ts·B/M"):
        AdmittanceController(PIDFeedforwardLoop(NOMINAL), mass_kg_m2=0.01, damping_nm_s_rad=5.0)


def test_the_name_registry_checks_names_for_any_caller():
    """check_controller_names is the one validation of controller names (CLI, sweeps, experiments)."""
    from exo_mj.control import HIGH_LEVEL_NAMES, LOW_LEVEL_NAMES, check_controller_names

    assert HIGH_LEVEL_NAMES == ("fdrc", "farc") and LOW_LEVEL_NAMES == ("c1", "c2", "c3")
    for high in (*HIGH_LEVEL_NAMES, None):
        for low in LOW_LEVEL_NAMES:
            check_controller_names(high, low)
    with pytest.raises(ParameterError, match=r"unknown high-level controller 'arc'; valid: 'farc', 'fdrc'"):
        check_controller_names("arc", "c1")
    with pytest.raises(ParameterError, match=r"unknown low-level controller 'c4'; valid: 'c1', 'c2', 'c3'"):
        check_controller_names("farc", "c4")
