"""The cascade on the full-order MuJoCo plant: tracking, force following, analytic limits, reuse."""

from __future__ import annotations

import numpy as np
import pytest

from exo_mj.control import make_controller
from exo_mj.experiments import SET1_REFERENCE, human_motion, set1_reference
from exo_mj.human import Hold
from exo_mj.metrics import run_metrics
from exo_mj.model import load_model
from exo_mj.sim import simulate

# One full Set1 cycle: 0 → 0.5 rad → 0 with 1 s dwells (12.7 s).
SET1_CYCLE_S = 12.7


@pytest.fixture(scope="module")
def set1_runs():
    km = load_model(interface_stiffness_nm_rad=0.0)
    out = {}
    for low in ("c1", "c2", "c3"):
        ctrl = make_controller(None, low, km.hyd, reference=set1_reference)
        res = simulate(km, ctrl, Hold(0.0), duration_s=SET1_CYCLE_S, record_poses=False)
        assert res.status == "completed", res.message
        out[low] = run_metrics(res.trajectory, km.hyd.valve_limit)
    return out


@pytest.mark.parametrize("low, rms_bound, max_bound", [("c1", 2e-2, 4e-2), ("c2", 2.5e-2, 5e-2), ("c3", 2.5e-3, 2e-2)])
def test_set1_tracking_is_bounded_and_small(set1_runs, low, rms_bound, max_bound):
    """Set1 (v_max 0.1 rad/s, a_max 0.3 rad/s²): each loop tracks the 0.5 rad stroke without
    saturating, with an rms error ≈ 2× below what it measures on this plant (C1 1.0e-2, C2
    1.2e-2, C3 1.0e-3 rad) so a regression of either loop is caught.  Bounded-and-small is what
    Theorem A promises; the size is set by the lumped disturbance C1/C2 cannot remove (the
    valve bias against leakage and gravity): a velocity error d gives C1 a steady z2 ≈ d·VF/kp.
    The max bound of C3 covers its start transient, before θ̂e has adapted.
    """
    m = set1_runs[low]
    assert m["track_err_rms_rad"] < rms_bound
    assert m["track_err_max_rad"] < max_bound
    assert m["valve_saturated_fraction"] == 0.0


def test_set1_adaptation_beats_deterministic_robust(set1_runs):
    """C3 removes the constant part of the lumped disturbance that C2 leaves: its rms error
    must be at least 3× smaller (measured ≈ 11× over one 12.7 s cycle)."""
    assert set1_runs["c3"]["track_err_rms_rad"] * 3 < set1_runs["c2"]["track_err_rms_rad"]


def test_set1_reference_matches_paper_limits():
    """The point-to-point reference respects v_max = 0.1 rad/s and a_max = 0.3 rad/s² (paper)
    and reaches both waypoints (to 1e-12 rad)."""
    t = np.arange(0.0, SET1_CYCLE_S, 1e-3)
    q, v = SET1_REFERENCE(t)
    assert np.max(np.abs(v)) == pytest.approx(0.1, abs=1e-12)
    assert np.max(np.abs(np.diff(v) / 1e-3)) <= 0.3 + 1e-9
    assert q.max() == pytest.approx(0.5, abs=1e-12) and q.min() == pytest.approx(0.0, abs=1e-12)


@pytest.fixture(scope="module")
def set2_runs():
    km = load_model()
    human = human_motion(0, 15.0)
    out = {}
    for high in ("fdrc", "farc"):
        res = simulate(km, make_controller(high, "c1", km.hyd), human, duration_s=15.0, record_poses=False)
        assert res.status == "completed", res.message
        out[high] = (res.trajectory, run_metrics(res.trajectory, km.hyd.valve_limit))
    return out


@pytest.mark.parametrize("high", ["fdrc", "farc"])
def test_force_loops_follow_the_human(set2_runs, high):
    """The exoskeleton follows the moving human (q_h spans ≈ 0.6 rad): |q − q_h| stays below
    0.04 rad and the interaction torque below 1.5 N·m (≈ 2× the measured 0.018 rad / 0.73 N·m
    of FDRC), and the valve never saturates."""
    traj, m = set2_runs[high]
    assert np.ptp(traj["qh_rad"]) > 0.3
    assert np.max(np.abs(traj["q_rad"] - traj["qh_rad"])) < 0.04
    assert m["f_hm_max_abs"] < 1.5
    assert m["valve_saturated_fraction"] == 0.0


def test_farc_reduces_interaction_force(set2_runs):
    """Paper, Set2: FARC achieves a smaller normalised interaction force than FDRC.  Its θ̂2
    adaptation adds a second integrator, so a ramp of q_h leaves no steady force; require a
    reduction of at least 20 % (paper: 30 %; measured ≈ 35 %)."""
    assert set2_runs["farc"][1]["f_hm_nrms"] < 0.8 * set2_runs["fdrc"][1]["f_hm_nrms"]


def test_fdrc_steady_ramp_force_matches_analysis():
    """Analytic limit of FDRC: on a ramp q_h = v·t the loop settles where ẋ2d = v, and with
    α1 = θ̂2/θ̂1 + k1·z1/θ̂1min that needs F_hm = θ̂1min·v/k1 (whatever K is).  Tolerance 3 %:
    the force sensor noise (0.05 N·m, integrated in x1) and encoder quantisation remain."""
    km = load_model()
    v = 0.1

    class Ramp:
        def __call__(self, t):
            t = np.asarray(t, dtype=float)
            return 0.1 + v * t, np.full_like(t, v)

    ctrl = make_controller("fdrc", "c1", km.hyd)
    tr = simulate(km, ctrl, Ramp(), duration_s=8.0, record_poses=False).trajectory
    late = tr["t_s"] > 5.0
    expected = ctrl.force_loop.theta1_min_nm_rad * v / ctrl.force_loop.k1_per_s
    assert np.mean(tr["f_hm"][late]) == pytest.approx(expected, rel=0.03)


def test_force_loop_holds_estimates_and_clamps_reference():
    """Anti-windup: with adapt=False (the cascade passes it while the valve saturates) β̂ is
    held exactly; α1 never leaves [alpha1_min_rad, alpha1_max_rad] however large z1 grows."""
    from exo_mj.control import ForceLoop, NominalModel

    km = load_model()
    loop = ForceLoop(NominalModel.from_hydraulics(km.hyd), alpha1_min_rad=-0.6, alpha1_max_rad=1.5)
    state = loop.initial_state(0.4, 0.0)
    held, out = loop.step(state, 0.0, 500.0, adapt=False)
    assert held.theta_hat == state.theta_hat
    moved, _ = loop.step(state, 0.0, 500.0, adapt=True)
    assert moved.theta_hat[1] != state.theta_hat[1]
    assert out.alpha1_rad == 1.5
    assert loop.step(state, 0.0, -500.0)[1].alpha1_rad == -0.6


PAPER_LOW_LEVEL = {"k2_per_s": 30.0, "gamma2_per_s2": 200.0}  #: the paper's C3 gains (k2; γ2 scaled)


@pytest.mark.parametrize(
    "payload_kg, gains, stable",
    [(1.72, None, True), (3.0, None, True), (5.0, None, False), (0.0, PAPER_LOW_LEVEL, False)],
    ids=["1.72kg", "3kg", "5kg", "paper-gains-0kg"],
)
def test_payload_stability_limit_and_the_paper_gains(payload_kg, gains, stable):
    """FARC+C3, human holding still at 0.4 rad, on the data-sheet rig: with the default
    k2 = 10 1/s bounded and calm with the paper's 1.72 kg and at 3 kg (joint velocity rms after
    2 s < 0.1 rad/s: encoder-count chatter is a few hundredths), but a limit cycle at 5 kg (the
    payload's inertia and gravity stiffness lower the oil column's frequency); with the paper's
    k2 = 30 1/s a limit cycle (> 0.3 rad/s) with no payload at all, the oil-column finding the
    docs report.  Guards both the margins and their report."""
    from exo_mj.experiments import build_experiment, configure

    km, ctrl, _ = build_experiment(configure("set3", payload_kg=payload_kg, duration_s=6.0), gains=gains)
    tr = simulate(km, ctrl, Hold(0.4), duration_s=6.0, record_poses=False).trajectory
    late = tr["t_s"] > 2.0
    v_rms = float(np.sqrt(np.mean(tr["qdot_rad_s"][late] ** 2)))
    if stable:
        assert v_rms < 0.1
    else:
        assert v_rms > 0.3


def test_reused_mjdata_gives_bit_identical_runs():
    """simulate() reuses one MjData per model (KneeExoModel.borrow_data); mj_resetDataKeyframe
    must restore all of it. A run on a fresh model, the same run after a different run on the
    same model (other seed, other controller, a diverging-free but different state), and again:
    all equal to the last bit (tolerance 0)."""
    human = human_motion(7, 2.0)

    def run(km, high="farc", low="c3", seed=0):
        return simulate(km, make_controller(high, low, km.hyd), human, duration_s=2.0, seed=seed).trajectory

    fresh = run(load_model())
    km = load_model()
    first = run(km)
    run(km, "fdrc", "c1", seed=5)  # dirties the scratch data with another state
    again = run(km)
    for name in fresh.columns:
        np.testing.assert_array_equal(first[name], fresh[name], err_msg=name)
        np.testing.assert_array_equal(again[name], fresh[name], err_msg=name)
    np.testing.assert_array_equal(again.body_pos_m, fresh.body_pos_m)


def test_borrowed_mjdata_is_never_shared_by_two_runs():
    """While one run holds the model's MjData, another run gets a new one; afterwards the
    reusable one is handed out again."""
    km = load_model()
    with km.borrow_data() as a:
        with km.borrow_data() as b:
            assert b is not a
    with km.borrow_data() as c:
        assert c is a
