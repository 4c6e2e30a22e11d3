"""Frequency-response measurement: the estimator against analytic transfer functions of the
paper's reduced-order plant, and the force loop's impedance against the force law's theory."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from exo_mj import cli
from exo_mj.control import make_controller
from exo_mj.control.reduced_order import ReducedOrderPlant, paper_hydraulics, simulate
from exo_mj.freqresp import (
    COHERENCE_MIN,
    Excitation,
    bandwidth_rad_s,
    estimate_response,
    low_level_excitation,
    measure_force_loop,
)
from exo_mj.model import load_model
from exo_mj.params import ParameterError

PLANT = load_model().hyd
TS = 0.01


def _c1_on_reduced_order_plant(exc: Excitation, **gains):
    """C1 tracking the multisine on Eq. 15 (θe = 0, Δe2 = 0, pressures fixed at mid supply)."""
    hyd = paper_hydraulics(PLANT)
    motion = exc.motion()

    def ref(t):
        q, v = motion(np.array([t]))
        return float(q[0]), float(v[0])

    ctrl = make_controller(None, "c1", hyd, reference=ref, **gains)
    nominal = ctrl.motion_loop.nominal
    plant = ReducedOrderPlant(nominal, x2_rad=exc.offset)
    r = simulate(ctrl, plant, 5 * exc.period_s, TS)
    assert np.max(np.abs(r["u"])) < nominal.valve_limit, "the valve must not saturate: the loop must stay linear"
    # ẋ2 = b·u with b = σ(x2)·(valve gain) (Eq. 15 with Q_L = u·gain); b varies by < 0.1 % over
    # the excursion of x2 (V1, V2 and cos x2 change little), so the plant is linear to that order.
    mid = plant.p1_pa
    b = nominal.sigma_1_m2(exc.offset) * nominal.valve_gain_m2_s(exc.offset, mid, mid, True, 0.0)
    f, h, coh, n_avg = estimate_response(motion(r["t_s"])[0], r["x2_rad"], TS, exc.period_samples, exc.bins)
    return f, h, coh, n_avg, -b, ctrl.motion_loop


def _c1_sampled_tf(omega, a, kp, vf):
    """x2 at the samples of x2_(k+1) = x2_k − a·ts·u_k, u_k = kp·(x2_k − r_k) − VF·ṙ_k (C1, Eq. 25,
    held for ts): X2/R = a·ts·(kp + jω·VF)/(e^(jωts) − 1 + a·ts·kp), exact for a periodic r
    sampled at ts, with ṙ = jω·r tone by tone."""
    z = np.exp(1j * omega * TS)
    return a * TS * (kp + 1j * omega * vf) / (z - 1 + a * TS * kp)


def test_h1_estimate_matches_the_sampled_c1_loop_on_the_reduced_order_plant():
    """Magnitude within 0.5 % and phase within 0.5° at every tone whose coherence is ≥ 0.99
    (noiseless plant: all of them).  Error budget: the plant's gain b varies by < 0.1 % over the
    excursion, and the transient decays by 0.5 per sample, gone after the dropped period."""
    exc = low_level_excitation(seed=3)
    f, h, coh, n_avg, a, loop = _c1_on_reduced_order_plant(exc)
    omega = 2 * math.pi * f
    ref = _c1_sampled_tf(omega, a, loop.kp_per_rad, loop.vf_s_per_rad)
    good = coh >= 0.99
    assert n_avg == 4 and good.all()
    assert np.max(np.abs(np.abs(h[good]) / np.abs(ref[good]) - 1)) < 5e-3
    assert np.max(np.abs(np.degrees(np.angle(h[good] / ref[good])))) < 0.5
    # Teeth: the continuous-time idealisation (a·VF ≈ 1 gives X2/R ≈ 1) is off by far more
    # than the tolerance at the top tones, in magnitude and in phase.
    assert np.max(np.abs(np.abs(h) - 1)) > 0.2 and np.max(np.abs(np.angle(h, deg=True))) > 20


def test_bandwidth_of_a_first_order_sampled_loop():
    """C1 without feed-forward (VF = 0) is the sampled first-order loop
    X2/R = a·ts·kp/(e^(jωts) − 1 + a·ts·kp) (near a·kp rad/s); its −3 dB frequency, found by
    root finding on the exact expression, is matched within 3 % by the interpolation between
    the measured tones (spaced by a factor of ≈ 1.25: linear interpolation in (log ω, dB) of a
    curve this smooth is off by a few tenths of a per cent there)."""
    exc = low_level_excitation(seed=1)
    f, h, coh, _, a, loop = _c1_on_reduced_order_plant(exc, vf_s_per_rad=0.0, kp_per_rad=10.0)
    omega = 2 * math.pi * f
    exact = brentq(lambda w: abs(_c1_sampled_tf(w, a, 10.0, 0.0)) - 1 / math.sqrt(2), 1.0, 100.0)
    assert omega[0] < exact < omega[-1]
    assert bandwidth_rad_s(omega, np.abs(h)) == pytest.approx(exact, rel=0.03)


def test_bandwidth_edge_cases():
    w = np.array([1.0, 10.0, 100.0])
    assert math.isnan(bandwidth_rad_s(w, np.array([1.0, 1.0, 0.8])))  # never below −3 dB
    assert math.isnan(bandwidth_rad_s(w, np.array([0.5, 0.4, 0.3])))  # already below at the first tone
    # −3 dB exactly halfway (in dB) between 10 and 100 rad/s → √1000 rad/s
    db = np.array([0.0, -3.0103 + 1.0, -3.0103 - 1.0])
    assert bandwidth_rad_s(w, 10 ** (db / 20)) == pytest.approx(math.sqrt(1000.0), rel=1e-3)


def test_estimate_needs_two_averaged_periods():
    x = np.zeros(2 * 64)
    with pytest.raises(ParameterError, match="need >= 3"):
        estimate_response(x, x, TS, 64, [1, 2])


def test_excitation_rejects_a_band_beyond_nyquist():
    with pytest.raises(ParameterError, match="f_hi < 50 Hz"):
        Excitation(0.1, 60.0, 10, 0.1, 0.02, 0.0)


def test_fdrc_impedance_at_low_frequency_is_theta1min_over_k1():
    """FDRC: α1 = θ̂2/θ̂1 + k1·∫F_hm dt/θ1min, so a knee that follows α1 moves at q̇ = k1·F_hm/θ1min;
    with the spring K in series, F_hm/q̇_h = (θ1min/k1)/(1 + jω·θ1min/(K·k1)).  At the lowest
    tone (0.6 rad/s, far below the low level's bandwidth) the MuJoCo loop must give this
    within 3 % in magnitude and 3° in phase (the filter and the low level add a few per cent
    of lag); FARC's integral action on θ̂2 must make the impedance clearly smaller there."""
    km = load_model()
    res = measure_force_loop("fdrc", "c1", duration_s=3 * 10.24)
    farc = measure_force_loop("farc", "c1", duration_s=3 * 10.24)
    ctrl = make_controller("fdrc", "c1", km.hyd)
    fl = ctrl.force_loop
    r = res.response
    assert res.status == "completed" and r.coherence[0] >= COHERENCE_MIN
    w = r.omega_rad_s[0]
    k, t1min, k1 = km.mech.interface_stiffness_nm_rad, fl.theta1_min_nm_rad, fl.k1_per_s
    theory = (t1min / k1) / (1 + 1j * w * t1min / (k * k1))
    assert abs(r.response[0]) == pytest.approx(abs(theory), rel=0.03)
    assert abs(np.degrees(np.angle(r.response[0] / theory))) < 3.0
    assert farc.response.magnitude[0] < 0.5 * abs(theory)


def test_cli_freqresp_writes_every_output(tmp_path, capsys):
    out = tmp_path / "fr"
    rc = cli.main(["freqresp", "--loop", "low", "--low", "c1", "--duration", "30.72", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "freqresp.json").read_text())
    (resp,) = data["responses"]
    assert set(data["bandwidth_rad_s"]) == {"c1"} and data["paper_bandwidth_rad_s"] == 20.0
    assert resp["n_averages"] == 2
    n = len(resp["frequency_hz"])
    assert n > 10 and all(len(resp[k]) == n for k in ("magnitude", "phase_deg", "coherence", "omega_rad_s"))
    # At the lowest tone, far below any bandwidth, a tracking loop follows its reference.
    assert abs(resp["magnitude_db"][0]) < 0.5 and abs(resp["phase_deg"][0]) < 5
    assert len((out / "freqresp.csv").read_text().splitlines()) == n + 1
    if "bode_png" in data["outputs"]:
        assert (out / "bode.png").stat().st_size > 10_000
    from exo_mj.record import read_rrd_scalars

    rrd = read_rrd_scalars(out / "freqresp.rrd")  # the time series; it reads the "time" timeline
    t, q = rrd["freqresp/c1/time/q_rad"]
    assert len(t) == round(30.72 / TS) and np.all(np.isfinite(q))
    assert "c1: -3 dB bandwidth" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["--loop", "low", "--high", "farc"],
        ["--loop", "low", "--duration", "15"],  # fewer than 1 + 2 periods of 10.24 s
    ],
)
def test_cli_freqresp_bad_input_exits_2(tmp_path, argv, capsys):
    assert cli.main(["freqresp", *argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("exo-mj: error:") and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv", [["--loop", "both"], ["--loop", "low", "--duration", "0"]])
def test_cli_freqresp_bad_arguments_exit_2(tmp_path, argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["freqresp", *argv, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
