"""The compiled tick (exo_mj.tick) against the readable loop of exo_mj.sim: every column of the
trajectory, the poses, the status, the message, the physics-step count, the progress calls and
the controller's state after the run are equal, bit for bit (tolerance 0), for every Table 1
row and Set1 with C1/C2/C3, with and without a command delay, for two noise seeds; failures
(a diverging plant, a non-finite command, Ctrl-C) end both loops alike; everything the tick
does not support runs the readable loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import default_xml, set_numeric

from exo_mj import tick
from exo_mj.control import make_controller
from exo_mj.experiments import TABLE1, build_experiment, configure
from exo_mj.human import Hold
from exo_mj.jit import native_usable
from exo_mj.model import load_model
from exo_mj.params import ParameterError
from exo_mj.sim import simulate

pytestmark = pytest.mark.skipif(not native_usable(), reason="the compiled tick needs numba")

DURATION_S = 1.5  # per run, after the default 2 s settling pre-roll
ROWS = [(r.experiment, r.high, r.low) for r in TABLE1] + [("set1", None, low) for low in ("c1", "c2", "c3")]


class ClosedValve:
    """A user controller: the valve held closed."""

    diagnostic_names: tuple[str, ...] = ()

    def reset(self, meas) -> None:
        pass

    def update(self, meas) -> float:
        return 0.0

    def diagnostics(self) -> dict:
        return {}


def _experiment(experiment, high, low, **kw):
    cfg = configure(experiment, high=high, low=low, duration_s=DURATION_S)
    return build_experiment(cfg, **kw)


def _both(make, **kw):
    """The readable loop's and the compiled tick's result, each with a fresh controller, and
    each one's progress calls."""
    out = []
    for native_tick in (False, True):
        km, controller, human = make()
        calls: list[float] = []
        res = simulate(km, controller, human, progress=calls.append, native_tick=native_tick, **kw)
        out.append((res, controller, calls))
    return out


def _assert_same(a, b):
    (ra, ca, pa), (rb, cb, pb) = a, b
    assert (ra.status, ra.message, ra.physics_steps, ra.settle_s) == (
        rb.status,
        rb.message,
        rb.physics_steps,
        rb.settle_s,
    )
    ta, tb = ra.trajectory, rb.trajectory
    assert sorted(ta.columns) == sorted(tb.columns)
    for name in ta.columns:
        assert np.array_equal(ta[name], tb[name], equal_nan=True), name
    for f in ("body_pos_m", "body_quat", "site_pos_m"):
        assert np.array_equal(getattr(ta, f), getattr(tb, f)), f
    assert pa == pb
    assert ca.diagnostics().keys() == cb.diagnostics().keys()
    assert np.array_equal(list(ca.diagnostics().values()), list(cb.diagnostics().values()), equal_nan=True)
    assert repr(ca.state) == repr(cb.state)  # repr: NaN equal to NaN, floats round-trip exact


@pytest.mark.parametrize("experiment, high, low", ROWS)
@pytest.mark.parametrize("delay, seed", [(0, 0), (1, 3)])
def test_bit_identical_to_the_readable_loop(experiment, high, low, delay, seed):
    """The Table 1 rows and Set1 C1–C3: the same trajectory to the last bit."""
    a, b = _both(
        lambda: _experiment(experiment, high, low),
        duration_s=DURATION_S,
        seed=seed,
        delay_samples=delay,
        record_poses=False,
    )
    assert a[0].status == "completed" and a[0].trajectory.n == round(DURATION_S / 0.01)
    _assert_same(a, b)


@pytest.mark.parametrize("settle_s, with_initial_act", [(0.0, True), (0.37, False)])
def test_poses_seed_delay_and_no_settling(settle_s, with_initial_act):
    """Poses recorded, a three-sample delay, seed 3, and a pre-roll of 0 samples from given
    chamber pressures and spool, or of 37 samples (not a whole block of pre-drawn noise)."""
    ps = load_model().hyd.supply_pressure_pa
    a, b = _both(
        lambda: _experiment("set3", "farc", "c3"),
        duration_s=DURATION_S,
        seed=3,
        delay_samples=3,
        settle_s=settle_s,
        initial_act=(0.4 * ps, 0.6 * ps, 0.05) if with_initial_act else None,
    )
    assert a[0].trajectory.body_pos_m.shape[0] == a[0].trajectory.n > 0
    _assert_same(a, b)


def _stiff_human_model(tmp_path):
    """A 300 N·m/rad human spring pressing 0.3 rad against the knee compresses chamber 1 past a
    4.7 MPa limit: the plant is declared diverged after a few samples."""
    path = tmp_path / "stiff.xml"
    path.write_text(set_numeric(default_xml(), "hyd_max_pressure_pa", "4.7e6"))
    return load_model(path, interface_stiffness_nm_rad=300.0)


@pytest.mark.parametrize("settle_s", [0.0, 2.0])
def test_divergence_ends_both_loops_alike(tmp_path, settle_s):
    """Diverging after t = 0 or during the settling pre-roll: same status, message and rows."""

    def make():
        km = _stiff_human_model(tmp_path)
        return km, make_controller("farc", "c3", km.hyd), Hold(0.3)

    a, b = _both(make, duration_s=1.0, q0_rad=0.0, settle_s=settle_s, record_poses=False)
    assert a[0].status == "failed" and "diverged at t =" in a[0].message
    assert ("settling" in a[0].message) == (settle_s > 0)
    per_sample = round(0.01 / make()[0].dt_s)  # physics steps of one 10 ms sample
    assert a[0].physics_steps > per_sample  # not in the first sample: the check inside a later call
    _assert_same(a, b)


@pytest.mark.parametrize("t_nan_s", [-0.5, 0.5])
def test_non_finite_command_ends_both_loops_alike(t_nan_s):
    """An x1d(t) that turns NaN at t_nan_s makes the command NaN: the run fails with the
    readable loop's message, in the pre-roll or after t = 0."""

    def x1d(t_s):
        return (math.nan, 0.0) if t_s >= t_nan_s else (0.0, 0.0)

    a, b = _both(lambda: _experiment("set3", "farc", "c3", gains={"x1d": x1d}), duration_s=1.0, record_poses=False)
    assert a[0].status == "failed" and "controller returned u = nan" in a[0].message
    _assert_same(a, b)


@pytest.mark.parametrize("record_poses", [True, False])
def test_interrupt_ends_both_loops_alike(record_poses):
    """Ctrl-C (a KeyboardInterrupt from the progress callback at 30 %) keeps the rows so far;
    without poses the compiled loop runs in chunks between progress calls (tick._run_chunked)."""

    def make_progress():
        def progress(fraction):
            if fraction >= 0.3 and fraction < 1.0:
                raise KeyboardInterrupt

        return progress

    out = []
    for native_tick in (False, True):
        km, controller, human = _experiment("set2", "fdrc", "c1")
        res = simulate(
            km,
            controller,
            human,
            duration_s=1.0,
            progress=make_progress(),
            native_tick=native_tick,
            record_poses=record_poses,
        )
        out.append((res, controller, []))
    assert out[0][0].status == "interrupted" and 0 < out[0][0].trajectory.n < 100
    _assert_same(*out)


def test_unsupported_loops_run_the_readable_loop():
    """The generic cascade, a user controller, the Python plugin and the impedance human are
    not the tick's: native_tick=None runs them on the readable loop, native_tick=True refuses."""
    km, ctrl, human = _experiment("set3", "farc", "c3")
    generic = make_controller("farc", "c3", km.hyd, fused=False)
    cases = [
        (km, generic, {}),
        (km, ClosedValve(), {}),
        (km, ctrl, {"native_plugin": False}),
    ]
    cfg = configure("set3", high="farc", low="c3", duration_s=DURATION_S, human_model="impedance")
    km_imp, ctrl_imp, _ = build_experiment(cfg)
    cases.append((km_imp, ctrl_imp, {}))
    for k, c, kw in cases:
        res = simulate(k, c, human, duration_s=0.1, record_poses=False, **kw)
        assert res.status == "completed"
        with pytest.raises(ParameterError, match="native_tick = True"):
            simulate(k, c, human, duration_s=0.1, native_tick=True, **kw)
    with pytest.raises(ParameterError, match="native_tick"):
        simulate(km, ctrl, human, duration_s=0.1, native_tick=1)
    from exo_mj.plant import Plant

    with Plant(km, native_plugin=False) as plant:
        assert not tick.supported(plant, ctrl)
    with Plant(km) as plant:
        assert tick.supported(plant, ctrl) and not tick.supported(plant, generic)


@pytest.mark.parametrize("duration_s", [0.05, 3.0, 300.0])
def test_chunked_loop_makes_the_readable_loops_progress_calls(duration_s):
    """Without poses, the samples between two progress calls run as one compiled call (at most
    tick.CHUNK_SAMPLES): the progress calls, their order and the trajectory equal the readable
    loop's for fewer samples than progress points (0.05 s), a chunk per progress point (3 s) and
    progress points farther apart than a chunk (300 s)."""
    out = []
    for native_tick in (False, True):
        km, controller, human = build_experiment(configure("set3", high="farc", low="c3", duration_s=duration_s))
        calls: list[float] = []
        res = simulate(
            km, controller, human, duration_s=duration_s, progress=calls.append, native_tick=native_tick,
            record_poses=False,
        )  # fmt: skip
        out.append((res, controller, calls))
    assert out[0][0].status == "completed" and out[0][2][0] == 0.0
    _assert_same(*out)


@pytest.mark.parametrize("record_poses", [True, False])
def test_per_sample_fallback_is_bit_identical(monkeypatch, record_poses):
    """Where compiled code cannot call MuJoCo's mj_step (fastpath.MJ_STEP_AVAILABLE false), the
    loop calls the compiled tick and ``mujoco.mj_step`` once per sample: the same bits."""
    monkeypatch.setattr(tick, "compiled_ticks", lambda: None)
    a, b = _both(lambda: _experiment("set4", "farc", "c2"), duration_s=DURATION_S, seed=2, record_poses=record_poses)
    _assert_same(a, b)
