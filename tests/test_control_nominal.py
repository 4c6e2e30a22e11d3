"""NominalModel: the reduced-order functions of Eq. 6 and the valve gain of Eq. 22."""

import math
from dataclasses import replace

import numpy as np
import pytest

from exo_mj.control.nominal import NominalModel
from exo_mj.control.reduced_order import paper_hydraulics
from exo_mj.model import load_model
from exo_mj.params import ParameterError

PLANT = load_model().hyd  #: the default model's hydraulics, the base of paper_hydraulics

HYD = paper_hydraulics(PLANT)


def test_omega_n_sq_matches_plant_hydraulic_stiffness():
    # Eq. 4: J·D(q) = h²·βe·(A1²/V1 + A2²/V2) + m·g·l_c·cos q, i.e. the plant record's
    # hydraulic stiffness when the controller's βe equals the plant's. Tolerance 1e-12
    # relative: the same formula evaluated in a different order (rounding only).
    nominal = NominalModel.from_hydraulics(HYD, bulk_modulus_pa=HYD.bulk_modulus_pa)
    j = 1.0 / nominal.inv_inertia_1_kg_m2
    mgl = nominal.gravity_1_s2 * j
    for q in np.linspace(-1.0, 1.5, 11):
        expected = HYD.hydraulic_stiffness_nm_rad(q) + mgl * math.cos(q)
        assert j * nominal.omega_n_sq_1_s2(q) == pytest.approx(expected, rel=1e-12)


def test_velocity_gain_matches_valve_feedforward():
    # With kq1 = (1/VF)·A1·h/√((Ps−Pr)/2), kq2 = kq1·A2/A1 and both ΔP = (Ps−Pr)/2, Eq. 6 gives
    # ẋ2/u = σ·(valve gain) = −(1/VF)·(1 − θ4/D(0)) exactly; this is what makes the paper's
    # VF = 0.6 the right feedforward for C1 on a valve sized so. Tolerance 1e-12 relative
    # (rounding only).
    base = NominalModel.from_hydraulics(HYD)
    kq1 = (
        (1.0 / 0.6)
        * base.area_1_m2
        * base.moment_arm_m
        / math.sqrt((base.supply_pressure_pa - base.return_pressure_pa) / 2)
    )
    nominal = replace(base, flow_gain_1=kq1, flow_gain_2=kq1 * base.area_2_m2 / base.area_1_m2)
    p_mid = 0.5 * (HYD.supply_pressure_pa + HYD.return_pressure_pa)
    d0 = nominal.omega_n_sq_1_s2(0.0)
    for positive in (True, False):
        gain = nominal.valve_gain_m2_s(0.0, p_mid, p_mid, positive, 0.0)
        expected = -(1.0 / 0.6) * (1.0 - nominal.gravity_1_s2 / d0)
        assert nominal.sigma_1_m2(0.0) * gain == pytest.approx(expected, rel=1e-12)
    assert nominal.phi2_s2(0.0) == pytest.approx(1.0 / d0, rel=1e-15)


def test_valve_gain_branch_and_floor():
    # Eq. 22 branch by sign (docs/notes.md §1) at asymmetric pressures, against hand-written formulae;
    # and the floor: with P1 = Ps (ΔP1 = 0 on the u > 0 branch) the gain uses min_dp instead.
    # Tolerance 1e-12 relative (rounding only).
    n = NominalModel.from_hydraulics(HYD)
    ps, pr, p1, p2, q = n.supply_pressure_pa, n.return_pressure_pa, 3.1e6, 0.9e6, 0.3
    v1, v2 = n.chamber_volumes_m3(q)
    a1, a2 = n.area_1_m2 / v1 * n.flow_gain_1, n.area_2_m2 / v2 * n.flow_gain_2
    pos = a1 * math.sqrt(ps - p1) + a2 * math.sqrt(p2 - pr)
    neg = a1 * math.sqrt(p1 - pr) + a2 * math.sqrt(ps - p2)
    assert n.valve_gain_m2_s(q, p1, p2, True, 0.0) == pytest.approx(pos, rel=1e-12)
    assert n.valve_gain_m2_s(q, p1, p2, False, 0.0) == pytest.approx(neg, rel=1e-12)
    floored = a1 * math.sqrt(1e5) + a2 * math.sqrt(p2 - pr)
    assert n.valve_gain_m2_s(q, ps, p2, True, 1e5) == pytest.approx(floored, rel=1e-12)


def test_from_hydraulics_copies_geometry_not_bulk_modulus():
    n = NominalModel.from_hydraulics(HYD)
    assert n.moment_arm_m == HYD.moment_arm_m and n.flow_gain_2 == HYD.flow_gain_2
    assert n.bulk_modulus_pa == 8.7e7 != HYD.bulk_modulus_pa
    assert n.stiffness_nm_rad == 45.0


def test_nominal_rejects_bad_values_with_clear_messages():
    with pytest.raises(ParameterError, match="valid fields are"):
        NominalModel.from_hydraulics(HYD, stiffnes_nm_rad=40.0)
    with pytest.raises(ParameterError, match="stiffness_nm_rad"):
        NominalModel.from_hydraulics(HYD, stiffness_nm_rad=-1.0)
    with pytest.raises(ParameterError, match="area_1_m2"):
        NominalModel.from_hydraulics(HYD, area_1_m2=0.0)


def test_chamber_volumes_have_one_source():
    """Plant record, hydraulic kernel and the controller's nominal model compute V1, V2 with the
    one function exo_mj.params.chamber_volumes: equal to the last bit at any angle."""
    from exo_mj import hydraulics
    from exo_mj.params import chamber_volumes

    n = NominalModel.from_hydraulics(PLANT)
    prm = hydraulics.param_vector(PLANT)
    for q in np.linspace(-0.6, 1.5, 41):
        want = chamber_volumes(
            float(q), PLANT.moment_arm_m, PLANT.area_1_m2, PLANT.area_2_m2, PLANT.volume_1_m3, PLANT.volume_2_m3
        )
        assert PLANT.chamber_volumes_m3(q) == want
        assert hydraulics.chamber_volumes_kernel(q, prm) == want
        assert n.chamber_volumes_m3(q) == want
