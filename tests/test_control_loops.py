"""Components: reference filter, force loop, C1 and C2/C3 one sample at a time."""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from exo_mj.control.force_loop import ForceLoop
from exo_mj.control.motion_loops import ARCMotionLoop, PIDFeedforwardLoop
from exo_mj.control.nominal import NominalModel
from exo_mj.control.reduced_order import paper_hydraulics
from exo_mj.control.reference_filter import ReferenceFilter
from exo_mj.measurement import Measurement
from exo_mj.model import load_model
from exo_mj.params import ParameterError

PLANT = load_model().hyd  #: the default model's hydraulics, the base of paper_hydraulics

NOMINAL = NominalModel.from_hydraulics(paper_hydraulics(PLANT))
P_MID = 0.5 * (NOMINAL.supply_pressure_pa + NOMINAL.return_pressure_pa)


def _meas(q=0.0, qdot=0.0, f=0.0, p1=P_MID, p2=P_MID, t=0.0):
    return Measurement(t, q, qdot, f, p1, p2)


def test_reference_filter_is_the_exact_zoh_discretisation():
    # Against a stiff-tolerance integration of ẍ = ωf²(α − x) − 2ζωf ẋ with α held on each
    # interval (the current sample's α over the interval ending at that sample). Tolerance
    # 1e-8 rad: solve_ivp at rtol = atol = 1e-11 over 50 steps.
    filt = ReferenceFilter(omega_f_rad_s=40.0, zeta_f=0.7)
    rng = np.random.default_rng(3)
    state, y = filt.initial_state(0.2), np.array([0.2, 0.0])
    w, z = filt.omega_f_rad_s, filt.zeta_f
    for alpha in rng.uniform(-1.0, 1.0, 50):
        state = filt.step(state, alpha)
        sol = solve_ivp(
            lambda t, s, alpha=alpha: [s[1], w * w * (alpha - s[0]) - 2 * z * w * s[1]],
            (0.0, filt.sample_time_s),
            y,
            rtol=1e-11,
            atol=1e-11,
        )
        y = sol.y[:, -1]
        assert state.x2d_rad == pytest.approx(y[0], abs=1e-8)
        assert state.x2d_dot_rad_s == pytest.approx(y[1], abs=1e-8)


def test_reference_filter_step_critically_damped():
    # ζ = 1: the step response rises monotonically to α (no overshoot) with unit DC gain.
    # Tolerance 1e-9 rad at 2 s = 80 time constants of the 40 rad/s double pole.
    filt = ReferenceFilter()
    state, x = filt.initial_state(0.0), []
    for _ in range(200):
        state = filt.step(state, 0.5)
        x.append(state.x2d_rad)
    assert np.all(np.diff(x) >= 0.0) and max(x) <= 0.5
    assert x[-1] == pytest.approx(0.5, abs=1e-9) and abs(state.x2d_dot_rad_s) < 1e-9


def test_force_loop_first_sample_by_hand():
    # Eqs. 8, 10, 14 for one sample, written out: x1 = ts·f, α1a = θ̂2/θ̂1 (ẋ1d = 0),
    # α1 = α1a + k1·z1/θ1min, θ̂2⁺ = θ̂2 + ts·Γ·z1. Tolerance: 1e-15 relative (same arithmetic).
    loop = ForceLoop(replace(NOMINAL, delta_1n_nm=3.0), theta2_from_first_sample=False)
    state, out = loop.step(loop.initial_state(0.4, 0.0), 0.0, 2.0)
    z1 = 0.01 * 2.0
    assert out.z1_nm_s == pytest.approx(z1, rel=1e-15)
    assert out.alpha1_rad == pytest.approx(3.0 / 45.0 + 20.0 * z1 / 35.0, rel=1e-15)
    assert state.theta_hat == pytest.approx((45.0, 3.0 + 0.01 * 60.0 * z1), rel=1e-15)
    # A positive z1 (the human has pushed towards +q) commands +q: α1 grows with z1.
    assert out.alpha1_rad > 3.0 / 45.0


def test_force_loop_bumpless_start():
    # θ̂2(0) = θ̂1·q0 + f0, so with no force the first α1 equals q0 (tolerance 1e-15 relative,
    # one division); the estimate is clipped into its projection bounds.
    loop = ForceLoop(NOMINAL)
    state = loop.initial_state(0.4, 0.0)
    assert state.theta_hat == (45.0, 45.0 * 0.4)
    _, out = loop.step(state, 0.0, 0.0)
    assert out.alpha1_rad == pytest.approx(0.4, rel=1e-15)
    assert loop.initial_state(0.3, 1.5).theta_hat[1] == 45.0 * 0.3 + 1.5
    assert loop.initial_state(3.0, 0.0).theta_hat[1] == loop.theta2_max_nm  # 45·3 > 100: clipped


def test_c1_is_eq25():
    # u = kp·z2 − VF·ẋ2d with the paper's kp = 30, VF = 0.6; exact (same arithmetic).
    c1 = PIDFeedforwardLoop(NOMINAL, kp_per_rad=30.0, vf_s_per_rad=0.6)
    _, out = c1.step(c1.initial_state(), _meas(q=0.01), 0.0, 0.2)
    assert out.u == 30.0 * 0.01 - 0.6 * 0.2 and out.u_raw == out.u
    assert math.isnan(out.theta_hat_e)


def test_c1_default_gains_follow_the_valve():
    # VF = 1/K_v of the nominal valve (exact: one division) and kp = k_loop·VF; so the nominal
    # plant q̇ = −K_v·u (reduced-order valve) under C1 gives ż2 = −k_loop·z2 for any valve.
    for scale in (0.5, 1.0, 2.0):
        nom = replace(NOMINAL, flow_gain_1=scale * NOMINAL.flow_gain_1, flow_gain_2=scale * NOMINAL.flow_gain_2)
        c1 = PIDFeedforwardLoop(nom)
        kv = nom.no_load_velocity_gain_rad_s()
        assert c1.vf_s_per_rad == 1.0 / kv
        assert c1.kp_per_rad == c1.loop_gain_per_s * c1.vf_s_per_rad
        assert c1.kp_per_rad * kv == pytest.approx(c1.loop_gain_per_s, rel=1e-14)
    # the paper's numbers are the same rule for its valve: kp/VF = 30/0.6 = 50 1/s
    c1 = PIDFeedforwardLoop(NOMINAL, vf_s_per_rad=0.6, loop_gain_per_s=50.0)
    assert c1.kp_per_rad == pytest.approx(30.0, rel=1e-15)


def test_c1_conditional_integration():
    # With ki > 0 the integral grows while unsaturated and freezes while saturated with z2
    # pushing further into saturation. Exact (additions of ts·z2).
    c1 = PIDFeedforwardLoop(NOMINAL, kp_per_rad=30.0, vf_s_per_rad=0.6, ki_per_rad_s=5.0)
    s, out = c1.step(c1.initial_state(), _meas(q=0.01), 0.0, 0.0)
    assert s.z2_integral_rad_s == 0.01 * 0.01 and out.u == 30.0 * 0.01
    s2, out = c1.step(s, _meas(q=0.5), 0.0, 0.0)
    assert out.u_raw > 1.0 and out.u == 1.0 and s2 == s


def test_arc_saturates_and_freezes_adaptation():
    # A 1 rad error asks for |u| > 1: u is clipped to ±valve_limit, u_raw is reported
    # unclipped and θ̂e does not move (anti-windup). A small error adapts θ̂e. Exact.
    c3 = ARCMotionLoop(NOMINAL)
    s0 = c3.initial_state()
    s, out = c3.step(s0, _meas(q=1.0), 0.0, 0.0)
    assert out.u == 1.0 and out.u_raw > 1.0 and s == s0
    s, out = c3.step(s0, _meas(q=-1.0), 0.0, 0.0)
    assert out.u == -1.0 and out.u_raw < -1.0 and s == s0
    s, out = c3.step(s0, _meas(q=0.001), 0.0, 0.0)
    assert abs(out.u_raw) < 1.0 and s.theta_hat_e > 0.0


def test_arc_command_inverts_the_valve_gain():
    # Eq. 22: u·(valve gain at the measured pressures, branch by sign α2) = α2, and
    # σ·α2 = ẋ2d − φ2·θ̂e − k2·z2 (Eq. 18, linear robust term). Tolerance 1e-12 relative.
    c2 = ARCMotionLoop(NOMINAL, gamma2_per_s2=0.0)
    q, p1, p2 = 0.2, 3.3e6, 1.1e6
    for x2d_dot in (0.3, -0.3):
        _, out = c2.step(c2.initial_state(), _meas(q=q, p1=p1, p2=p2), q + 0.002, x2d_dot)
        alpha2 = (x2d_dot - c2.k2_per_s * (-0.002)) / NOMINAL.sigma_1_m2(q)
        gain = NOMINAL.valve_gain_m2_s(q, p1, p2, alpha2 >= 0, 0.02 * NOMINAL.supply_pressure_pa)
        assert out.u_raw * gain == pytest.approx(alpha2, rel=1e-12)
        assert np.sign(out.u) == -np.sign(x2d_dot)


def test_adaptation_scaling_places_linearised_poles():
    # Scaling note: Γ2·φ̂2(0)² = γ2, so s² + k2·s + Γ2·φ̂2² has a double root at −k2/2 = −5 1/s
    # with the defaults (tolerance 1e-6 absolute: a double root is found to √eps), and roots
    # −10 and −20 1/s with the paper's k2 = 30, γ2 = 200 (tolerance 1e-9 relative).
    c3 = ARCMotionLoop(NOMINAL)
    poles = np.roots([1.0, c3.k2_per_s, c3.gamma2_per_s6 * NOMINAL.phi2_s2(0.0) ** 2])
    assert poles == pytest.approx([-5.0, -5.0], abs=1e-6)
    paper = ARCMotionLoop(NOMINAL, k2_per_s=30.0, gamma2_per_s2=200.0)
    poles = np.sort(np.roots([1.0, paper.k2_per_s, paper.gamma2_per_s6 * NOMINAL.phi2_s2(0.0) ** 2]))
    assert poles == pytest.approx([-20.0, -10.0], rel=1e-9)
    assert c3.theta_e_max_rad_s3 * NOMINAL.phi2_s2(0.0) == pytest.approx(0.6, rel=1e-12)


def test_loops_reject_bad_configuration():
    with pytest.raises(ParameterError, match="outside the projection bounds"):
        ForceLoop(replace(NOMINAL, stiffness_nm_rad=100.0))
    with pytest.raises(ParameterError, match="eps1_n2m2s"):
        ForceLoop(NOMINAL, robust1="smooth")
    with pytest.raises(ParameterError, match="valid"):
        ARCMotionLoop(NOMINAL, robust2="sliding")
    with pytest.raises(ParameterError, match="k2_per_s"):
        ARCMotionLoop(NOMINAL, k2_per_s=0.0)
    with pytest.raises(ParameterError, match="omega_f_rad_s"):
        ReferenceFilter(omega_f_rad_s=-1.0)
