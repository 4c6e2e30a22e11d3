"""Physics of the plant: conservation laws, analytic limits, stiff-solver cross-check, errors."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import default_xml, set_numeric
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from exo_mj.human import Hold, SumOfSines
from exo_mj.hydraulics import eq1_rhs, null_pressures, orifice_root, pressure_rates
from exo_mj.jit import numba_available
from exo_mj.model import ModelError, load_model, make_plugin
from exo_mj.params import SensorParams
from exo_mj.sim import initial_state, simulate

NOISELESS = SensorParams(force_noise_nm=0.0, pressure_noise_pa=0.0)


class ValveSequence:
    """Open-loop controller: piecewise-constant u from (t_start, u) pairs."""

    diagnostic_names: tuple[str, ...] = ()

    def __init__(self, steps):
        self.steps = steps

    def u(self, t: float) -> float:
        val = 0.0
        for t0, v in self.steps:
            if t >= t0 - 1e-12:
                val = v
        return val

    def reset(self, meas) -> None:
        pass

    def update(self, meas) -> float:
        return self.u(meas.t_s)

    def diagnostics(self) -> dict:
        return {}


def test_oil_mass_conserved_with_closed_valve(write_model):
    """Valve closed, no leakage: ρ ∝ exp(P/βe) so m_i ∝ V_i·exp(P_i/βe) is invariant.

    The human spring drives the shank so both volumes change.  Tolerance 1e-5 relative: the
    semi-implicit step freezes V during a 0.25 ms step, an O(dt) error measured at ~2e-6.
    """
    xml = set_numeric(default_xml(), "hyd_leakage_m3_s_pa", "0")
    xml = set_numeric(xml, "valve_internal_leakage_m3_s", "0")
    km = load_model(write_model(xml))
    human = SumOfSines(amplitudes_rad=(0.3,), frequencies_hz=(0.5,), phases_rad=(0.0,), offset_rad=0.2)
    res = simulate(km, ValveSequence([(0.0, 0.0)]), human, duration_s=4.0, sensors=NOISELESS, settle_s=0.0)
    tr = res.trajectory
    hp = km.hyd
    assert res.status == "completed"
    assert np.ptp(tr["p1_pa"]) > 5e5, "the spring must actually compress the oil for the test to mean anything"
    for p, v in zip((tr["p1_pa"], tr["p2_pa"]), hp.chamber_volumes_m3(tr["q_rad"])):
        mass = v * np.exp(p / hp.bulk_modulus_pa)
        assert np.max(np.abs(mass / mass[0] - 1.0)) < 1e-5


def test_steady_speed_matches_orifice_equation(write_model):
    """Constant opening, no gravity, no spring, no leakage: the steady speed solves

        kq1·u·√(Ps − P1) = A1·h·v,  kq2·u·√(P2 − Pr) = A2·h·v,
        h·(A1·P1 − A2·P2) = B·v + A·S(v)          (q̇ = −v for u > 0)

    Tolerance 0.2 %: the laminar smoothing changes g(Δp) by (Δp_lam/Δp)²/4 ≈ 1e-4 here.
    """
    xml = default_xml().replace('gravity="0 0 -9.81"', 'gravity="0 0 0"')
    xml = set_numeric(xml, "hyd_leakage_m3_s_pa", "0")
    xml = set_numeric(xml, "valve_internal_leakage_m3_s", "0")
    km = load_model(write_model(xml), interface_stiffness_nm_rad=0.0)
    hp, mech = km.hyd, km.mech
    u = 0.05  # about 0.24 rad/s: 0.6 rad of travel in 2.5 s, inside the joint range
    res = simulate(km, ValveSequence([(0.0, u)]), Hold(1.4), duration_s=2.5, sensors=NOISELESS, settle_s=0.0)
    v_sim = -float(np.mean(res.trajectory["qdot_rad_s"][-50:]))

    def residual(v: float) -> float:
        p1 = hp.supply_pressure_pa - (hp.area_1_m2 * hp.moment_arm_m * v / (hp.flow_gain_1 * u)) ** 2
        p2 = hp.return_pressure_pa + (hp.area_2_m2 * hp.moment_arm_m * v / (hp.flow_gain_2 * u)) ** 2
        friction = mech.damping_nms * v + hp.coulomb_nm * 2 / math.pi * math.atan(hp.coulomb_slope_s_rad * v)
        return hp.moment_arm_m * (hp.area_1_m2 * p1 - hp.area_2_m2 * p2) - friction

    v_ref = brentq(residual, 1e-6, 2.0)
    assert abs(v_sim - v_ref) / v_ref < 2e-3


def test_payload_gravity_torque_after_xml_edit(write_model):
    """After editing the payload mass in a copy of the XML, qfrc_bias at rest equals
    (m_s·l_s + m_p·l_p)·g·sin q.  Tolerance 1e-9 relative (floating point only)."""
    xml = default_xml().replace(
        '<inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>',
        '<inertial pos="0 0 0" mass="1.72" diaginertia="0 0 0"/>',
    )
    km = load_model(write_model(xml))
    m = km.model
    d = mujoco.MjData(m)
    mgl = 9.81 * (1.8 * 0.34478623253582774 + 1.72 * 0.40)
    assert km.mech.gravity_nm == pytest.approx(mgl, rel=1e-9)
    assert km.mech.payload_kg == 1.72
    for q in (-0.5, 0.3, 1.2):
        d.qpos[:] = 0.0
        d.qpos[km.knee_qpos] = q
        d.qpos[km.human_qpos] = q  # spring relaxed
        mujoco.mj_forward(m, d)
        # qfrc_bias is the torque needed to hold the posture: +m g l_c sin q.
        assert d.qfrc_bias[km.knee_dof] == pytest.approx(mgl * math.sin(q), rel=1e-9)


def _paper_eq1(t, y, u, hp, inertia, gravity, damping):
    """Eq. 1 of the paper written out here, independently of exo_mj.hydraulics (errata of
    docs/notes.md §1: V1 = Vh1 − A1·h·q, V2 = Vh2 + A2·h·q, signed orifice root), ideal valve,
    no leakage, no laminar region, no human spring."""
    q, qd, p1, p2 = y
    ps, pr = hp.supply_pressure_pa, hp.return_pressure_pa
    a1, a2, h, be = hp.area_1_m2, hp.area_2_m2, hp.moment_arm_m, hp.bulk_modulus_pa

    def sroot(x):
        return math.copysign(math.sqrt(abs(x)), x)

    if u >= 0:
        q1, q2 = hp.flow_gain_1 * u * sroot(ps - p1), hp.flow_gain_2 * u * sroot(p2 - pr)
    else:
        q1, q2 = hp.flow_gain_1 * u * sroot(p1 - pr), hp.flow_gain_2 * u * sroot(ps - p2)
    v1, v2 = hp.volume_1_m3 - a1 * h * q, hp.volume_2_m3 + a2 * h * q
    friction = hp.coulomb_nm * 2 / math.pi * math.atan(hp.coulomb_slope_s_rad * qd)
    qdd = (-h * (p1 * a1 - p2 * a2) - gravity * math.sin(q) - damping * qd - friction) / inertia
    return [qd, qdd, be / v1 * (a1 * h * qd + q1), be / v2 * (-a2 * h * qd - q2)]


def _radau_error(dt_s: float) -> tuple[float, float]:
    """Max |Δq| [rad] and max |ΔP|/Ps of the MuJoCo plant against Radau on Eq. 1."""
    overrides = {
        "hyd_leakage_m3_s_pa": 0.0,
        "hyd_null_leakage_m3_s_pa": 0.0,
        "hyd_laminar_dp_pa": 0.0,
        "hyd_spool_bandwidth_rad_s": 0.0,
    }
    kq1 = load_model().hyd.flow_gain_1
    overrides["hyd_flow_gain_2"] = kq1 * 1.131e-4 / 3.142e-4  # A2/A1 of the default model
    km = load_model(interface_stiffness_nm_rad=0.0, hyd_overrides=overrides)
    km.model.opt.timestep = dt_s
    # An area-matched spool (kq2 = kq1·A2/A1), so that the meter-in chamber does not cavitate
    # when gravity overruns the knee (Eq. 1 has no cavitation floor), and openings that keep the
    # knee inside the joint range (Eq. 1 has no end stops): the reversal at 0.3 s intensifies
    # chamber 2 above Ps.
    q0 = 0.0
    steps = [(0.0, 0.15), (0.3, -0.2), (0.6, 0.075), (0.9, -0.025), (1.2, 0.25), (1.5, 0.0)]
    valve = ValveSequence(steps)
    duration = 1.8
    tr = simulate(km, valve, Hold(q0), duration_s=duration, sensors=NOISELESS, settle_s=0.0).trajectory
    hp, mech = km.hyd, km.mech
    y = np.array([q0, 0.0, *null_pressures(mech.gravity_nm * math.sin(q0), hp)])
    breaks = [s[0] for s in steps] + [duration]
    t = tr["t_s"]
    ys = []
    for i, (t0, t1) in enumerate(zip(breaks[:-1], breaks[1:])):
        u = steps[i][1]
        sol = solve_ivp(
            _paper_eq1,
            (t0, t1),
            y,
            method="Radau",
            rtol=1e-9,
            atol=[1e-10, 1e-9, 1e-2, 1e-2],
            dense_output=True,
            args=(u, hp, mech.J_kgm2, mech.gravity_nm, mech.damping_nms),
        )
        sel = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        ys.append(sol.sol(t[sel]))
        y = sol.y[:, -1]
    ref = np.hstack(ys)
    q_err = float(np.max(np.abs(ref[0] - tr["q_rad"])))
    p_err = max(np.max(np.abs(ref[2] - tr["p1_pa"])), np.max(np.abs(ref[3] - tr["p2_pa"]))) / hp.supply_pressure_pa
    assert np.ptp(tr["q_rad"]) > 0.3 and np.max(tr["p2_pa"]) > hp.supply_pressure_pa, "sequence must excite the plant"
    return q_err, float(p_err)


def test_plant_matches_stiff_radau_reference():
    """Pressure error < 0.3 % of Ps and angle error < 1e-4 rad at the default step over a valve
    sequence that reverses flow, intensifies chamber 2 above Ps and travels 0.4 rad.  The bounds
    are twice the work-precision diagram's 0.15 % and 3e-5 rad at 1 ms (docs/performance.md),
    well inside the step criterion's 1 % of Ps."""
    q_err, p_err = _radau_error(load_model().dt_s)  # the default step (1 ms)
    assert p_err < 0.003
    assert q_err < 1e-4


def test_halving_dt_does_not_increase_error():
    """The step is second order for smooth flows, but Eq. 1's pure orifice root (no laminar
    region) has no derivative at Δp = 0, which the sequence crosses when it reverses the flow
    and intensifies chamber 2, so here the error falls about as dt: halving dt should about
    halve it; require a fall of at least 25 % (a broken coupling does not converge)."""
    e1 = _radau_error(2e-3)
    e2 = _radau_error(1e-3)
    assert e2[0] <= 0.75 * e1[0]
    assert e2[1] <= 0.75 * e1[1]


def test_library_rhs_equals_the_papers_equation():
    """exo_mj.hydraulics.eq1_rhs (and so the plant's kernels) equals the independent Eq. 1
    above at random states and openings, including a non-ideal default spool (eq1_rhs treats
    the valve as ideal): 1e-12 relative."""
    overrides = {"hyd_leakage_m3_s_pa": 0.0, "hyd_null_leakage_m3_s_pa": 0.0, "hyd_laminar_dp_pa": 0.0}
    km = load_model(interface_stiffness_nm_rad=0.0, hyd_overrides=overrides)
    hp, mech = km.hyd, km.mech
    assert hp.spool_bandwidth_rad_s > 0
    rng = np.random.default_rng(5)
    for _ in range(200):
        y = [rng.uniform(-0.5, 1.4), rng.uniform(-1, 1), rng.uniform(1e4, 6e6), rng.uniform(1e4, 6e6)]
        u = rng.uniform(-1, 1)
        ref = _paper_eq1(0.0, y, u, hp, mech.J_kgm2, mech.gravity_nm, mech.damping_nms)
        got = eq1_rhs(0.0, np.array(y), lambda _t, u=u: u, hp, mech.J_kgm2, mech.gravity_nm, mech.damping_nms)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9)
    # and the pressure rates with leakage switched on add exactly the two leakage flows
    km2 = load_model()
    p1, p2, q, qd, u = 1.5e6, 3.0e6, 0.3, 0.1, 0.2
    r = pressure_rates(q, qd, u, p1, p2, km2.hyd)
    r0 = pressure_rates(
        q, qd, u, p1, p2, km.hyd.__class__(**{**km2.hyd.__dict__, "leakage_m3_s_pa": 0.0, "null_leakage_m3_s_pa": 0.0})
    )
    h = km2.hyd
    v1, v2 = h.chamber_volumes_m3(q)
    s = h.supply_pressure_pa + h.return_pressure_pa
    ql, cn = h.leakage_m3_s_pa * (p1 - p2), h.null_leakage_m3_s_pa
    assert r[0] - r0[0] == pytest.approx(h.bulk_modulus_pa / v1 * (-ql + cn * (s - 2 * p1)), rel=1e-9)
    assert r[1] - r0[1] == pytest.approx(h.bulk_modulus_pa / v2 * (ql + cn * (s - 2 * p2)), rel=1e-9)


def _kicked_response(km, d, n: int, kick_rad_s: float = 0.01) -> np.ndarray:
    """Knee angle [rad] over ``n`` physics steps with the plugin, after a velocity kick."""
    d.qvel[km.knee_dof] = kick_rad_s
    qs = np.empty(n)
    with km.plugin(d):
        for i in range(n):
            mujoco.mj_step(km.model, d)
            qs[i] = d.qpos[km.knee_qpos]
    return qs


def test_oil_column_natural_frequency():
    """Closed valve, no leakage/damping/friction/spring: small oscillations about q = 0 have
    ω² = (h²βe(A1²/V1 + A2²/V2) + m g l_c)/J.  Tolerance 0.5 % (period from zero crossings)."""
    km = load_model(
        interface_stiffness_nm_rad=0.0,
        hyd_overrides={"hyd_leakage_m3_s_pa": 0.0, "hyd_null_leakage_m3_s_pa": 0.0, "knee_coulomb_nm": 0.0},
    )
    m = km.model
    m.dof_damping[km.knee_dof] = 0.0
    d = mujoco.MjData(m)
    initial_state(km, d, 0.0, 0.0)
    n = 8000
    qs = _kicked_response(km, d, n)
    t = np.arange(1, n + 1) * m.opt.timestep
    zc = np.where((qs[:-1] < 0) & (qs[1:] >= 0))[0]
    tc = t[zc] - qs[zc] / (qs[zc + 1] - qs[zc]) * m.opt.timestep
    w_sim = 2 * math.pi / np.mean(np.diff(tc))
    w_ref = math.sqrt((km.hyd.hydraulic_stiffness_nm_rad(0.0) + km.mech.gravity_nm) / km.mech.J_kgm2)
    assert abs(w_sim - w_ref) / w_ref < 5e-3


def test_orifice_root_limits():
    """g(Δp) → sign·√|Δp| far from 0 (rel 1e-3 at 30·Δp_lam) and Δp/√Δp_lam near 0;
    its analytic slope matches a central difference to 1e-6 relative."""
    lam = 5e4
    for dp in (-3e6, 1.5e6):
        assert orifice_root(dp, lam)[0] == pytest.approx(math.copysign(math.sqrt(abs(dp)), dp), rel=1e-3)
    assert orifice_root(10.0, lam)[0] == pytest.approx(10.0 / math.sqrt(lam), rel=1e-6)
    for dp in (-2e5, -10.0, 3e4, 7e6):
        h = 1e-3 * max(abs(dp), 1.0)
        num = (orifice_root(dp + h, lam)[0] - orifice_root(dp - h, lam)[0]) / (2 * h)
        assert orifice_root(dp, lam)[1] == pytest.approx(num, rel=1e-6)


@pytest.mark.parametrize(
    "fast",
    [
        False,
        pytest.param(True, marks=pytest.mark.skipif(not numba_available(), reason="numba is not installed")),
    ],
)
def test_pressures_are_mujoco_state(fast):
    """[P1, P2, x_v] live in d.act: mj_getState/mj_setState replays the run bit for bit, with
    the Python and with the native plugin."""
    km = load_model()
    m = km.model
    d = mujoco.MjData(m)
    initial_state(km, d, 0.3, 0.35)
    d.ctrl[km.plugin_ids.cylinder] = 0.2
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    with km.plugin(d, fast=fast):
        mujoco.mj_step(m, d, nstep=100)
        mujoco.mj_getState(m, d, state, spec)
        mujoco.mj_step(m, d, nstep=200)
        first = np.concatenate([d.qpos, d.act])
        mujoco.mj_setState(m, d, state, spec)
        mujoco.mj_step(m, d, nstep=200)
        second = np.concatenate([d.qpos, d.act])
    assert np.array_equal(first, second)


def test_same_inputs_same_output():
    """Determinism, noise included: same seed → identical trajectories; other seed → not."""
    km = load_model()
    human = SumOfSines()
    runs = [
        simulate(km, ValveSequence([(0.0, 0.05)]), human, duration_s=0.5, seed=s, settle_s=0.0).trajectory
        for s in (3, 3, 4)
    ]
    for name in ("q_rad", "p1_pa", "meas_f_hm_nm"):
        assert np.array_equal(runs[0][name], runs[1][name])
    assert not np.array_equal(runs[0]["meas_f_hm_nm"], runs[2]["meas_f_hm_nm"])


@pytest.mark.parametrize("name", ["hyd_bulk_modulus_pa", "valve_rated_flow_m3_s", "knee_coulomb_nm"])
def test_missing_numeric_is_named(write_model, name):
    xml = "\n".join(line for line in default_xml().splitlines() if f'name="{name}"' not in line)
    with pytest.raises(ModelError, match=name):
        load_model(write_model(xml))


def test_out_of_range_numeric_names_range(write_model):
    xml = set_numeric(default_xml(), "hyd_bulk_modulus_pa", "-5")
    with pytest.raises(ModelError, match=r"hyd_bulk_modulus_pa.*valid range"):
        load_model(write_model(xml))


def test_malformed_and_incomplete_models(write_model, tmp_path):
    with pytest.raises(ModelError, match="not found"):
        load_model(tmp_path / "nope.xml")
    with pytest.raises(ModelError, match="malformed"):
        load_model(write_model(default_xml()[:-40]))
    xml = default_xml().replace('name="payload"', 'name="cargo"')
    with pytest.raises(ModelError, match=r"no body named 'payload'.*cargo"):
        load_model(write_model(xml))
    xml = default_xml().replace('integrator="Euler"', 'integrator="RK4"')
    with pytest.raises(ModelError, match="integrator"):
        load_model(write_model(xml))


def test_divergence_is_reported_with_time_and_state(write_model):
    """A human spring of 5000 N·m/rad pressing 1 rad against a closed valve compresses
    chamber 1 past hyd_max_pressure_pa: the run stops as 'failed', naming the time and the
    state, and keeps the rows simulated so far."""
    xml = set_numeric(default_xml(), "hyd_max_pressure_pa", "4.7e6")
    km = load_model(write_model(xml), interface_stiffness_nm_rad=5000.0)
    res = simulate(
        km, ValveSequence([(0.0, 0.0)]), Hold(1.0), q0_rad=0.0, duration_s=2.0, sensors=NOISELESS, settle_s=0.0
    )
    assert res.status == "failed"
    assert "diverged at t =" in res.message and "P1 =" in res.message
    assert 0 < res.trajectory.n < 200


def test_null_leakage_damping_matches_linearisation(write_model):
    """Centred valve, no gravity, no friction: the valve's null leakage holds both chambers at
    (Ps + Pr)/2 and the human spring balances the resulting −h(A1 − A2)(Ps + Pr)/2.  A small
    velocity kick about that equilibrium rings at the frequency and damping ratio of the
    linearised (q, q̇, P1, P2) model: the responses agree to 5 % of the peak at a 0.25 ms step
    (the phase error of first-order time stepping at dt·ω ≈ 0.02 accumulates over the cycles
    of the response)."""
    xml = default_xml().replace('gravity="0 0 -9.81"', 'gravity="0 0 0"')
    xml = set_numeric(xml, "knee_coulomb_nm", "0")
    km = load_model(write_model(xml))
    hp, mech = km.hyd, km.mech
    m = km.model
    m.opt.timestep = 2.5e-4  # a quarter of the default: the test is of the physics; the step's error is Radau's test
    m.dof_damping[km.knee_dof] = 0.0
    k = mech.interface_stiffness_nm_rad
    p_mid = 0.5 * (hp.supply_pressure_pa + hp.return_pressure_pa)
    tau = -hp.moment_arm_m * (hp.area_1_m2 - hp.area_2_m2) * p_mid
    qh, q0 = 0.8, 0.8 + tau / k  # K·(qh − q0) + τ = 0
    d = mujoco.MjData(m)
    initial_state(km, d, q0, qh)
    a = km.plugin_ids.act_adr
    d.act[a : a + 3] = (p_mid, p_mid, 0.0)
    n = 2000
    qs = _kicked_response(km, d, n) - q0
    # Linearisation: x = (q, q̇, P1, P2).
    v1, v2 = hp.chamber_volumes_m3(q0)
    h, a1, a2, be = hp.moment_arm_m, hp.area_1_m2, hp.area_2_m2, hp.bulk_modulus_pa
    cl, dn, j = hp.leakage_m3_s_pa, 2 * hp.null_leakage_m3_s_pa, mech.J_kgm2
    jac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / j, 0.0, -h * a1 / j, h * a2 / j],
            [0.0, be / v1 * a1 * h, -be / v1 * (cl + dn), be / v1 * cl],
            [0.0, -be / v2 * a2 * h, be / v2 * cl, -be / v2 * (cl + dn)],
        ]
    )
    ev = np.linalg.eigvals(jac)
    lam = ev[np.argmax(ev.imag)]
    assert -lam.real / abs(lam) > 0.02, "the null leakage must damp the oil column measurably"
    from scipy.linalg import expm

    t = np.arange(1, n + 1) * m.opt.timestep
    x0 = np.array([0.0, 0.01, 0.0, 0.0])
    q_lin = np.array([(expm(jac * ti) @ x0)[0] for ti in t[::10]])
    err = np.max(np.abs(qs[::10] - q_lin)) / np.max(np.abs(q_lin))
    assert err < 0.05


def test_mjcf_sensors_agree_with_the_plugin():
    """The cylinder torque reaches MuJoCo as *actuator* force: the MJCF's actuatorfrc sensor
    reads −h(A1·P1 − A2·P2) of the pressures at the step's start (the torque of the step), and
    the joint/tendon sensors read the state (exact to 1e-9 relative: same numbers through
    MuJoCo's sensor pipeline)."""
    from exo_mj.hydraulics import cylinder_torque_nm

    km = load_model()
    m = km.model
    d = mujoco.MjData(m)
    initial_state(km, d, 0.3, 0.35)
    d.ctrl[km.plugin_ids.cylinder] = 0.2
    d.qvel[km.knee_dof] = 0.05
    with km.plugin(d):
        mujoco.mj_forward(m, d)
    a = km.plugin_ids.act_adr
    sd, adr = d.sensordata, km.sensor_adr
    assert sd[adr["cylinder_torque"]] == pytest.approx(cylinder_torque_nm(d.act[a], d.act[a + 1], km.hyd), rel=1e-9)
    assert sd[adr["knee_q"]] == pytest.approx(0.3, rel=1e-12)
    assert sd[adr["knee_qdot"]] == pytest.approx(0.05, rel=1e-12)
    assert sd[adr["human_q"]] == pytest.approx(0.35, rel=1e-12)
    assert sd[adr["hmi_deflection"]] == pytest.approx(0.05, rel=1e-9)


def _free_response(dt_s: float, *, coulomb_nm: float | None, damping_nms: float | None) -> np.ndarray:
    """q, P1, P2 at the 10 ms samples over 0.3 s: valve held at u = 0.05 from rest plus a
    0.2 rad/s kick, human detached, the step ``dt_s`` set before the plugin is made."""
    km = load_model(
        interface_stiffness_nm_rad=0.0, hyd_overrides=None if coulomb_nm is None else {"knee_coulomb_nm": coulomb_nm}
    )
    m = km.model
    m.opt.timestep = dt_s
    if damping_nms is not None:
        m.dof_damping[km.knee_dof] = damping_nms
    d = mujoco.MjData(m)
    initial_state(km, d, 0.3, 0.3)
    d.qvel[km.knee_dof] = 0.2
    d.ctrl[km.plugin_ids.cylinder] = 0.05
    a = km.plugin_ids.act_adr
    rows = []
    with km.plugin(d):
        for _ in range(30):
            mujoco.mj_step(m, d, nstep=int(round(0.01 / dt_s)))
            rows.append([d.qpos[km.knee_qpos], d.act[a], d.act[a + 1]])
    return np.array(rows)


def test_hydraulic_step_is_second_order():
    """Without the two dissipative terms MuJoCo and the plugin take first order on purpose
    (joint damping, implicit in MuJoCo's Euler; the Coulomb term, at the last step's
    velocity), the leapfrog step with ROS2 pressures converges at second order: halving dt from
    1 to 0.5 ms divides the error in q, P1 and P2 (against a 0.01 ms step) by 4, within 3.5–4.5.
    With the default damping and Coulomb term the error still falls, but towards first order."""
    kw = {"coulomb_nm": 0.0, "damping_nms": 0.0}
    ref = _free_response(1e-5, **kw)
    e1 = np.abs(_free_response(1e-3, **kw) - ref).max(axis=0)
    e2 = np.abs(_free_response(5e-4, **kw) - ref).max(axis=0)
    assert np.all((3.5 < e1 / e2) & (e1 / e2 < 4.5)), e1 / e2
    full = {"coulomb_nm": None, "damping_nms": None}
    ref = _free_response(1e-5, **full)
    f1 = np.abs(_free_response(1e-3, **full) - ref).max(axis=0)
    f2 = np.abs(_free_response(5e-4, **full) - ref).max(axis=0)
    assert np.all(f1 / f2 > 1.5), f1 / f2


@pytest.mark.parametrize(
    "fast", [False, pytest.param(True, marks=pytest.mark.skipif(not numba_available(), reason="numba"))]
)
@pytest.mark.parametrize("integrator", ["mjINT_EULER", "mjINT_IMPLICITFAST"])
def test_kick_predicts_mujocos_velocity_update(fast, integrator):
    """The pressures drift with the knee velocity the plugin predicts for the end of the step;
    it must be the velocity MuJoCo's Euler (or implicitfast) update then produces (to 1e-12
    rad/s), with the human spring, gravity, joint damping, the Coulomb term and an applied
    torque acting."""
    km = load_model()
    m, d = km.model, mujoco.MjData(km.model)
    m.opt.integrator = getattr(mujoco.mjtIntegrator, integrator)
    initial_state(km, d, 0.4, 0.5)
    d.qvel[km.knee_dof] = 0.3
    d.ctrl[km.plugin_ids.cylinder] = -0.2
    d.qfrc_applied[km.knee_dof] = 0.7
    dof, a = km.knee_dof, km.plugin_ids.act_adr
    from exo_mj.hydraulics import cylinder_torque_nm, friction_torque_kernel, param_vector

    with make_plugin(m, d, km.hyd, km.plugin_ids, fast=fast) as plugin:
        for _ in range(50):
            mujoco.mj_forward(m, d)  # what mj_step computes before it integrates
            other = d.qfrc_passive[dof] - d.qfrc_bias[dof] + d.qfrc_applied[dof]
            other += friction_torque_kernel(d.qvel[dof], param_vector(km.hyd))
            tau = cylinder_torque_nm(d.act[a], d.act[a + 1], km.hyd)
            want = d.qvel[dof] + m.opt.timestep * (tau + other) / plugin.step_inertia_kgm2
            mujoco.mj_step(m, d)
            assert d.qvel[dof] == pytest.approx(want, abs=1e-12)
