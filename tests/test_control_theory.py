"""The paper's Main Results on its own reduced-order plant (Eqs. 7, 15).

Theorem A (Eq. 24) is checked in a continuous-time approximation: laws and plant run at
dt = 1e-4 s, 1/300 of the fastest closed-loop time constant, with the "smooth" robust terms
so that Eqs. 11 and 19 hold. Theorem B and the C2/C3 contrast run at the paper's ts = 10 ms.
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from exo_mj.control import make_controller
from exo_mj.control.force_loop import ForceLoop
from exo_mj.control.nominal import NominalModel
from exo_mj.control.reduced_order import ReducedOrderPlant, paper_hydraulics, simulate
from exo_mj.model import load_model

PLANT = load_model().hyd  #: the default model's hydraulics, the base of paper_hydraulics

DT = 1e-4
# Eq. 24 tolerance: V may exceed the bound by 1 % of the bound. At DT the sampled laws differ
# from the continuous ones by O(λ·DT) ≈ 0.5 % per time constant (ZOH of u, rectangle-rule x1).
MARGIN = 1.01


def _bound(t, v0, eps, lam):
    """Eq. 24 with ω = 1: e^(−λt)·V(0) + ε/λ·(1 − e^(−λt))."""
    return np.exp(-lam * t) * v0 + eps / lam * (1.0 - np.exp(-lam * t))


# --- Theorem A, high level ------------------------------------------------------------------
# The local loop of the theorem: x2 = α1 exactly (ideal low level). The loop is linear in x2,
# so the large initial α1 (z1(0) = −50 N·m·s) has no physical meaning and needs none.
# Narrow test bounds θ1 ∈ [35, 50], θ2 ∈ [−20, 20] keep h1 small, so that with ε1 = 300 the
# smooth term adds only ≈ 3 % to k1 and the transient part of the bound is nearly attained.
THETA1_TRUE, DELTA1 = 40.0, 2.0


def _force_loop_run(gamma, eps, theta1_min=35.0, duration=0.5):
    nominal = NominalModel.from_hydraulics(paper_hydraulics(PLANT))
    x1d = lambda t: (50.0 + 2.0 * math.sin(4.0 * t), 8.0 * math.cos(4.0 * t))  # noqa: E731
    loop = ForceLoop(
        nominal,
        sample_time_s=DT,
        gamma_theta2_per_s2=gamma,
        robust1="smooth",
        eps1_n2m2s=eps,
        delta1_nm=DELTA1,
        theta1_min_nm_rad=theta1_min,
        theta1_max_nm_rad=50.0,
        theta2_min_nm=-20.0,
        theta2_max_nm=20.0,
        x1d=x1d,
        theta2_from_first_sample=False,
    )
    plant = ReducedOrderPlant(
        nominal,
        theta1_nm_rad=THETA1_TRUE,
        theta2_nm=-12.0,
        delta1_nm=lambda t: DELTA1 * math.sin(7.0 * t + 0.3),
    )
    n = int(round(duration / DT))
    t = np.arange(n + 1) * DT
    v = np.empty(n + 1)
    state, x1, x2 = loop.initial_state(0.0, 0.0), 0.0, 0.0
    v[0] = 0.5 * (x1 - x1d(0.0)[0]) ** 2
    for k in range(n):
        state, out = loop.step(state, t[k], plant.interaction_torque_nm(t[k], x2))
        x2 = out.alpha1_rad
        x1 += DT * plant.interaction_torque_nm(t[k] + DT / 2, x2)  # α1 held: midpoint is exact but for Δ1
        v[k + 1] = 0.5 * (x1 - x1d(t[k + 1])[0]) ** 2
    return t, v, _bound(t, v[0], eps, 2.0 * THETA1_TRUE / 35.0 * loop.k1_per_s)


@pytest.mark.parametrize("gamma", [0.0, 60.0], ids=["fdrc", "farc"])
@pytest.mark.parametrize("eps", [300.0, 3.0], ids=["transient", "disturbance"])
def test_eq24_force_loop(gamma, eps):
    t, v, bound = _force_loop_run(gamma, eps)
    assert np.all(v <= MARGIN * bound)
    if eps == 300.0:
        # The bound is nearly attained after the first 20 ms, so the test has teeth.
        assert np.max(v[t > 0.02] / bound[t > 0.02]) > 0.8


def test_eq24_force_loop_check_detects_a_violated_assumption():
    # Negative control: dividing by θ1min = 42 > θ1 = 40 breaks θ1/θ1min ≥ 1, the decay rate
    # falls to 2·(40/42)·k1 < λ1, and the same check must fail by clearly more than MARGIN.
    t, v, bound = _force_loop_run(60.0, 300.0, theta1_min=42.0)
    assert np.max(v / bound) > 1.05


# --- Theorem A, low level -------------------------------------------------------------------
# TrackingController (C2/C3) on Eq. 15 with x2d = 0.2 + 0.1·sin 3t from x2(0) = 0, a constant
# θe = −50 rad/s³ (opposing the initial error) and Δe2 = 0.02·sin(11t + 0.5) rad/s = δ2.
# θe_max is narrowed to 0.05 rad/s / φ̂2(0) and the valve limit raised to 100 so the valve never
# saturates (Theorem A assumes Q_L = α2); with ε2 = 1e-2 the smooth term adds ≈ 1 % to k2.
DELTA2 = 0.02


def _motion_loop_run(low, eps, flow_gain_scale=1.0, duration=0.5):
    hyd = paper_hydraulics(PLANT, valve_limit=100.0)
    ref = lambda t: (0.2 + 0.1 * math.sin(3.0 * t), 0.3 * math.cos(3.0 * t))  # noqa: E731
    ctrl = make_controller(
        None,
        low,
        hyd,
        reference=ref,
        sample_time_s=DT,
        robust2="smooth",
        eps2_rad2_per_s=eps,
        delta2_rad_s=DELTA2,
        theta_e_velocity_bound_rad_s=0.05,
        k2_per_s=30.0,  # the paper's k2: Theorem A holds for any k2 > 0; a fast decay sharpens the checks
    )
    nominal = ctrl.motion_loop.nominal
    plant_model = replace(
        nominal,
        flow_gain_1=nominal.flow_gain_1 * flow_gain_scale,
        flow_gain_2=nominal.flow_gain_2 * flow_gain_scale,
    )
    plant = ReducedOrderPlant(
        plant_model, theta_e_rad_s3=-50.0, delta_e2_rad_s=lambda t: DELTA2 * math.sin(11.0 * t + 0.5)
    )
    r = simulate(ctrl, plant, duration, DT)
    assert np.max(np.abs(r["ctrl_u_raw"])) < 100.0
    v = 0.5 * (r["x2_rad"] - np.array([ref(t)[0] for t in r["t_s"]])) ** 2
    return r["t_s"], v, _bound(r["t_s"], v[0], eps, 2.0 * ctrl.motion_loop.k2_per_s)


@pytest.mark.parametrize("low", ["c2", "c3"])
@pytest.mark.parametrize("eps", [1e-2, 1e-4], ids=["transient", "disturbance"])
def test_eq24_motion_loop(low, eps):
    t, v, bound = _motion_loop_run(low, eps)
    assert np.all(v <= MARGIN * bound)
    if eps == 1e-2:
        assert np.max(v[t > 0.02] / bound[t > 0.02]) > 0.9


def test_eq24_motion_loop_check_detects_a_violated_assumption():
    # Negative control: the theorem assumes σ known. A plant valve 10 % weaker than the model
    # lowers the decay rate to ≈ 0.9·2k2 and the same check must fail by more than MARGIN.
    t, v, bound = _motion_loop_run("c3", 1e-2, flow_gain_scale=0.9)
    assert np.max(v / bound) > 1.05


# --- Theorem B and the adaptation contrasts (ts = 10 ms) ------------------------------------
TS, SUBSTEPS = 0.01, 10


def test_theorem_b_farc_removes_the_offset_fdrc_leaves():
    # Constant θ2 = 10 N·m, Δ1 = 0, θe = 0, full cascade (force loop → filter → C2), the
    # paper's θ̂2(0) = 0. FDRC (θ̂2 ≡ 0): at equilibrium f_hm = 0 ⇒ x2 = θ2/θ1 = α1 = k1·z1/θ1min, so
    # z1 → θ1min·θ2/(θ1·k1) = 0.4375 N·m·s; checked to 1 % (exact at equilibrium; 10 s is
    # > 25 time constants of the slowest pole). FARC: z1 → 0 (below 1e-6 N·m·s, i.e. < 1e-5
    # of the FDRC offset) and θ̂2 → θ2·θ̂1/θ1 = 11.25 N·m (1 %).
    hyd = paper_hydraulics(PLANT)
    result = {}
    for high in ("fdrc", "farc"):
        ctrl = make_controller(high, "c2", hyd, theta2_from_first_sample=False)
        plant = ReducedOrderPlant(ctrl.motion_loop.nominal, theta2_nm=10.0)
        result[high] = simulate(ctrl, plant, 10.0, TS, SUBSTEPS)
    offset = 35.0 * 10.0 / (40.0 * 20.0)
    assert result["fdrc"]["ctrl_z1"][-1] == pytest.approx(offset, rel=0.01)
    assert abs(result["farc"]["ctrl_z1"][-1]) < 1e-6
    assert result["farc"]["ctrl_theta_hat_2"][-1] == pytest.approx(10.0 * 45.0 / 40.0, rel=0.01)
    for r in result.values():  # both hold the joint where the human puts it
        assert r["x2_rad"][-1] == pytest.approx(10.0 / 40.0, rel=1e-3)


def _c2_k2(hyd) -> float:
    """k2 of the default C2 (the C3 criterion below is relative to C2's offset)."""
    return make_controller(None, "c2", hyd, reference=lambda t: (0.1, 0.0)).motion_loop.k2_per_s


@pytest.mark.parametrize("low", ["c1", "c2", "c3"])
def test_constant_lumped_disturbance(low):
    # Constant θe = 180 rad/s³ (φ2·θe ≈ 0.15 rad/s, inside θe_max = 0.6 rad/s / φ̂2(0)), x2d ≡ 0.1 rad, from rest at
    # x2 = 0.1. Steady errors (exact at equilibrium, checked to 5 % after 3 s ≥ 30 time
    # constants): C2: z2 = φ2·θe/k2 (Eq. 20 with θ̂e ≡ 0); C1: σ·(valve gain)·kp·z2 + φ2·θe = 0;
    # C3 removes it: |z2| < 1e-3 of C2's.
    hyd = paper_hydraulics(PLANT)
    ctrl = make_controller(None, low, hyd, reference=lambda t: (0.1, 0.0))
    nominal = ctrl.motion_loop.nominal
    plant = ReducedOrderPlant(nominal, theta_e_rad_s3=180.0, x2_rad=0.1)
    r = simulate(ctrl, plant, 3.0, TS, SUBSTEPS)
    z2, x2 = r["ctrl_z2"][-1], r["x2_rad"][-1]
    c2_offset = nominal.phi2_s2(x2) * 180.0 / _c2_k2(hyd)
    if low == "c2":
        assert z2 == pytest.approx(c2_offset, rel=0.05)
    elif low == "c1":
        gain = nominal.sigma_1_m2(x2) * nominal.valve_gain_m2_s(x2, plant.p1_pa, plant.p2_pa, True, 0.0)
        kp = ctrl.motion_loop.kp_per_rad
        assert z2 == pytest.approx(-nominal.phi2_s2(x2) * 180.0 / (gain * kp), rel=0.05)
    else:
        assert abs(z2) < 1e-3 * c2_offset
        assert r["ctrl_theta_hat_e"][-1] == pytest.approx(180.0, rel=1e-3)
