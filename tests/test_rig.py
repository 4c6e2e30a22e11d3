"""The rig from component data: data sheet → coefficients, valve figures, equilibria, oil-column mode."""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from exo_mj import rig
from exo_mj.hydraulics import param_vector, pressure_rates_kernel
from exo_mj.model import DEFAULT_MODEL_PATH, ModelError, load_model

KM = load_model()
HP = KM.hyd
MECH = KM.mech

#: A small two-stage servo valve: 3.9 L/min at 70 bar total drop; leakage and bandwidth
#: illustrative.  Values short in decimal, so that the MJCF text holds them exactly.
SHEET = {
    "valve_rated_flow_m3_s": 6.5e-5,
    "valve_rated_dp_pa": 7.0e6,
    "valve_internal_leakage_m3_s": 8.0e-6,
    "valve_pilot_flow_m3_s": 5.0e-6,
    "valve_leakage_dp_pa": 2.1e7,
    "valve_bandwidth_hz": 60.0,
    "valve_flow_ratio": 1.0,
}


def _sheet_model(tmp_path, sheet: dict, keep_derived: bool = False):
    """The default model with its valve data sheet replaced by ``sheet`` (absent keys removed);
    ``keep_derived`` also gives the coefficients the sheet determines, as a conflicting model would."""
    spec = mujoco.MjSpec.from_file(str(DEFAULT_MODEL_PATH))
    for name in rig.DATASHEET_NUMERIC_FIELDS:
        if spec.numeric(name) is not None:
            spec.delete(spec.numeric(name))
    for name, value in sheet.items():
        spec.add_numeric(name=name, data=[value])
    if keep_derived:
        for name, value in (
            rig.ValveDatasheet(**{rig.DATASHEET_NUMERIC_FIELDS[k]: v for k, v in SHEET.items()}).coefficients().items()
        ):
            spec.add_numeric(name=name, data=[value])
    path = tmp_path / "sheet.xml"
    path.write_text(spec.to_xml())
    return path


def test_datasheet_coefficients_and_rated_flow_round_trip(tmp_path):
    km = load_model(_sheet_model(tmp_path, SHEET))
    k = SHEET["valve_rated_flow_m3_s"] / math.sqrt(SHEET["valve_rated_dp_pa"] / 2)
    assert km.hyd.flow_gain_1 == pytest.approx(k, rel=1e-15)
    assert km.hyd.flow_gain_2 == pytest.approx(k, rel=1e-15)
    spool_leak = SHEET["valve_internal_leakage_m3_s"] - SHEET["valve_pilot_flow_m3_s"]
    assert km.hyd.null_leakage_m3_s_pa == pytest.approx(spool_leak / SHEET["valve_leakage_dp_pa"], rel=1e-15)
    assert km.hyd.spool_bandwidth_rad_s == pytest.approx(2 * math.pi * 60.0, rel=1e-15)
    plant = km.plant_dict()
    # the rated flow the plant reports is the data sheet's, at the data sheet's drop (exact algebra)
    assert plant["valve_rated_flow_l_min"] == pytest.approx(3.9, rel=1e-12)
    assert plant["valve_rated_flow_m3_s"] == SHEET["valve_rated_flow_m3_s"]


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        ({"valve_rated_flow_m3_s": -1e-5}, "valve_rated_flow_m3_s"),
        ({"valve_rated_dp_pa": 0.0}, "valve_rated_dp_pa"),
        ({"valve_internal_leakage_m3_s": 1e-3, "valve_pilot_flow_m3_s": 0.0}, "rated flow"),
        ({"valve_pilot_flow_m3_s": 1e-3}, "pilot"),
    ],
)
def test_datasheet_out_of_range_names_the_value(tmp_path, edit, needle):
    with pytest.raises(ModelError, match=needle):
        load_model(_sheet_model(tmp_path, {**SHEET, **edit}))


def test_datasheet_and_coefficients_together_are_refused(tmp_path):
    with pytest.raises(ModelError, match="give one of the two"):
        load_model(_sheet_model(tmp_path, SHEET, keep_derived=True))


def test_incomplete_datasheet_is_refused(tmp_path):
    partial = {k: v for k, v in SHEET.items() if k != "valve_bandwidth_hz"}
    with pytest.raises(ModelError, match="valve_bandwidth_hz"):
        load_model(_sheet_model(tmp_path, partial))


def test_null_pressure_gain_matches_the_linearised_bridge():
    """Blocked ports at null: each port's orifice gain against 2·Cn of leakage, so
    d(PA − PB)/du = (kq1 + kq2)·√((Ps − Pr)/2)/(2·Cn).  The laminar smoothing of the orifice
    root changes √Δp by (Δp_lam/Δp)²/4 ≈ 1e-4 at Δp = (Ps − Pr)/2: tolerance 1e-3."""
    expected = (HP.flow_gain_1 + HP.flow_gain_2) * math.sqrt((HP.supply_pressure_pa - HP.return_pressure_pa) / 2)
    expected /= 2 * HP.null_leakage_m3_s_pa
    assert rig.null_pressure_gain_pa(HP) == pytest.approx(expected, rel=1e-3)
    assert rig.null_pressure_gain_pa(replace(HP, null_leakage_m3_s_pa=0.0)) == math.inf


def test_null_leakage_figure_is_one_port_path():
    figures = rig.valve_figures(HP)
    path_flow = HP.null_leakage_m3_s_pa * (HP.supply_pressure_pa - HP.return_pressure_pa) / 2
    assert figures["valve_null_leakage_l_min"] == pytest.approx(path_flow * 60000.0, rel=1e-14)


@pytest.mark.parametrize(("q", "u"), [(0.0, 0.0), (0.4, 0.003), (1.0, -0.02)])
def test_pressure_equilibrium_is_where_a_stiff_solver_settles(q, u):
    """Eq. 1's pressure rows at a held spool and a locked knee, integrated by Radau for 30 s
    (≫ the slowest leakage time constant V/(βe·Kc) ≈ 0.05 s), end at the equilibrium:
    tolerance 1 Pa (2e-7 of Ps), the solver's own accuracy."""
    prm = param_vector(HP)
    p_eq = rig.pressure_equilibrium(HP, q, u)
    sol = solve_ivp(
        lambda t, p: pressure_rates_kernel(q, 0.0, u, p[0], p[1], prm),
        (0.0, 30.0),
        [2.0e6, 2.0e6],
        method="Radau",
        rtol=1e-10,
        atol=1e-3,
    )
    np.testing.assert_allclose(sol.y[:, -1], p_eq, atol=1.0)


def test_oil_column_mode_analytic_limits():
    """Without damping terms the mode is √((k_h + m·g·l_c)/J) (q = 0); with viscous friction
    alone it is a plain mass-spring-damper, ζ = B/(2·√((k_h + m·g·l_c)·J)).  Tolerance 1e-6
    (the pressure states add only the exact hydraulic spring when no conductance is left)."""
    k = HP.hydraulic_stiffness_nm_rad(0.0) + MECH.gravity_nm
    mode = rig.oil_column_mode(HP, MECH.J_kgm2, MECH.gravity_nm, MECH.damping_nms, 0.0)
    assert mode.undamped_rad_s == pytest.approx(math.sqrt(k / MECH.J_kgm2), rel=1e-6)
    only_b = replace(HP, leakage_m3_s_pa=0.0, null_leakage_m3_s_pa=0.0, coulomb_nm=0.0)
    # a tiny null leakage fixes the centred valve's pressures; it adds ζ of order 1e-9
    only_b = replace(only_b, null_leakage_m3_s_pa=1e-20)
    mode_b = rig.oil_column_mode(only_b, MECH.J_kgm2, MECH.gravity_nm, MECH.damping_nms, 0.0)
    assert mode_b.damping_ratio == pytest.approx(MECH.damping_nms / (2 * math.sqrt(k * MECH.J_kgm2)), rel=1e-6)
    assert set(mode.damping_by_term) == set(rig.DAMPING_TERMS)


def test_operating_point_balances_gravity():
    """Holding at q = 0.4 rad: the cylinder torque at the equilibrium pressures equals m·g·l_c·sin q."""
    from exo_mj.hydraulics import cylinder_torque_kernel

    u, p1, p2 = rig.operating_point(HP, MECH.gravity_nm, MECH.damping_nms, 0.4)
    tau = cylinder_torque_kernel(p1, p2, param_vector(HP))
    assert tau == pytest.approx(MECH.gravity_nm * math.sin(0.4), rel=1e-9)
    assert abs(u) < HP.valve_limit
