"""The native (numba) hydraulic plugin against the readable Python one.

Both plugins call the same kernels of exo_mj.hydraulics (numba compiles those very function
objects), so they must agree.  Tolerances:

* one kernel evaluation: 1e-12 relative.  Same IEEE-754 operations in the same order (numba
  compiles without fastmath, so nothing is reassociated); what may differ is a libm call
  (pow, atan) or a contracted multiply-add, a few ulp.
* trajectories: 1e-9 relative to each signal's range.  Those ulp-level differences pass
  through ~10⁴ steps of a stiff, closed-loop plant; 1e-9 still leaves orders of magnitude
  below any modelling difference (a wrong sign or term moves P by > 1e-3 of its range).
"""

from __future__ import annotations

import ctypes
import math
import subprocess
import sys
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from test_plant import ValveSequence

from exo_mj import hydraulics as hy
from exo_mj import jit
from exo_mj.control import make_controller
from exo_mj.experiments import human_motion
from exo_mj.model import load_model, make_plugin
from exo_mj.params import SensorParams
from exo_mj.sim import initial_state, simulate

needs_numba = pytest.mark.skipif(not jit.numba_available(), reason="numba is not installed (extra 'fast')")
NOISELESS = SensorParams(force_noise_nm=0.0, pressure_noise_pa=0.0)
KERNEL_RTOL = 1e-12
TRAJECTORY_RTOL = 1e-9


@pytest.fixture(scope="module")
def km():
    return load_model()


@pytest.fixture(scope="module")
def fp():
    pytest.importorskip("numba")
    from exo_mj import fastpath

    fastpath.warm_up()
    return fastpath


def _simulate(km, fast: bool, controller, human, duration_s: float, sensors=SensorParams(), seed: int = 0):
    """exo_mj.sim.simulate with the chosen plugin."""
    res = simulate(
        km, controller, human, duration_s=duration_s, sensors=sensors, seed=seed, record_poses=False, native_plugin=fast
    )
    assert res.status == "completed", res.message
    return res.trajectory


def _assert_same_trajectory(a, b, names=("q_rad", "qdot_rad_s", "p1_pa", "p2_pa", "xv")) -> None:
    for name in names:
        scale = float(np.max(np.abs(a[name])))
        np.testing.assert_allclose(b[name], a[name], rtol=TRAJECTORY_RTOL, atol=TRAJECTORY_RTOL * scale, err_msg=name)


# -- one source of truth ----------------------------------------------------------------------
@needs_numba
def test_compiled_kernels_are_the_python_kernels(fp):
    """numba compiles the very function objects the Python plugin calls: no second copy."""
    assert set(fp.compiled) == {f.__name__ for f in hy.KERNELS}
    for f in hy.KERNELS:
        assert fp.compiled[f.__name__].py_func is f


@needs_numba
@pytest.mark.parametrize("laminar_dp_pa", [0.0, 5e4])
def test_kernels_agree_at_random_states(fp, km, laminar_dp_pa):
    """Every kernel, compiled and interpreted, at random states covering both valve branches,
    reversed flow (P above Ps), the cavitation floor and the pure-root branch (Δp_lam = 0)."""
    hp = replace(km.hyd, laminar_dp_pa=laminar_dp_pa)
    prm = hy.param_vector(hp)
    prm_arr = np.array(prm)
    rng = np.random.default_rng(1)
    ps = hp.supply_pressure_pa
    c = fp.compiled
    for _ in range(300):
        q, qd = rng.uniform(-0.5, 1.5), rng.uniform(-3.0, 3.0)
        xv, u = rng.uniform(-1.2, 1.2, size=2) * hp.valve_limit
        p1, p2 = rng.uniform(-0.1 * ps, 1.5 * ps, size=2)
        dt = 2.5e-4
        for name, args in (
            ("orifice_root", (p1 - p2, laminar_dp_pa)),
            ("chamber_volumes_kernel", (q,)),
            ("valve_flows_kernel", (xv, p1, p2)),
            ("pressure_rates_kernel", (q, qd, xv, p1, p2)),
            ("spool_step_kernel", (xv, u, dt)),
            ("pressure_step_kernel", (q, qd, xv, p1, p2, dt)),
            ("cylinder_torque_kernel", (p1, p2)),
            ("friction_torque_kernel", (qd,)),
            ("actuator_update_kernel", (q, qd, u, p1, p2, xv, dt, rng.uniform(0.1, 2.0), rng.uniform(-20.0, 20.0))),
        ):
            full = args if name == "orifice_root" else (*args, prm)
            want = np.atleast_1d(getattr(hy, name)(*full))
            got = np.atleast_1d(c[name](*(args if name == "orifice_root" else (*args, prm_arr))))
            np.testing.assert_allclose(got, want, rtol=KERNEL_RTOL, atol=0.0, err_msg=name)


# -- the plugins agree ------------------------------------------------------------------------
@needs_numba
def test_open_loop_valve_sequence_same_results(fp, km):
    """The stiff-reference valve sequence of test_plant (flow reversal, intensification above
    Ps, 0.4 rad of travel) with a moving human spring: P1, P2, q, q̇, x_v agree."""
    steps = [(0.0, 0.3), (0.3, -0.4), (0.6, 0.15), (0.9, -0.05), (1.2, 0.5), (1.5, 0.0)]
    human = human_motion(3, 1.8)
    py = _simulate(km, False, ValveSequence(steps), human, 1.8, sensors=NOISELESS)
    nb = _simulate(km, True, ValveSequence(steps), human, 1.8, sensors=NOISELESS)
    assert np.ptp(py["p1_pa"]) > 1e6 and np.ptp(py["q_rad"]) > 0.1, "the sequence must excite the plant"
    _assert_same_trajectory(py, nb)


@needs_numba
def test_closed_loop_same_results(fp, km):
    """FARC + C3 with sensor noise (same seed): the loop feeds every difference back, so this
    is the most sensitive comparison; trajectories and controller outputs agree."""
    human = human_motion(0, 3.0)
    py = _simulate(km, False, make_controller("farc", "c3", km.hyd), human, 3.0, seed=5)
    nb = _simulate(km, True, make_controller("farc", "c3", km.hyd), human, 3.0, seed=5)
    assert np.ptp(py["p1_pa"]) > 1e5 and np.ptp(py["u"]) > 0.0
    _assert_same_trajectory(py, nb, names=("q_rad", "qdot_rad_s", "p1_pa", "p2_pa", "xv", "u", "f_hm", "meas_f_hm_nm"))


@needs_numba
def test_friction_only_matches(fp):
    """The friction actuator alone (valve closed, zero stiffness): coasting against A·S(q̇)
    and B gives the same decay on both paths."""
    km = load_model(interface_stiffness_nm_rad=0.0)
    out = {}
    for fast in (False, True):
        d = mujoco.MjData(km.model)
        initial_state(km, d, 0.4, 0.4)
        d.qvel[km.knee_dof] = 0.5
        with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=fast):
            mujoco.mj_step(km.model, d, nstep=4000)
        out[fast] = np.concatenate([d.qpos, d.qvel, d.act, d.actuator_force])
    np.testing.assert_allclose(out[True], out[False], rtol=TRAJECTORY_RTOL, atol=0.0)


# -- installation semantics -------------------------------------------------------------------
@needs_numba
def test_native_callbacks_are_installed_without_trampoline(fp, km):
    """Inside the ``with`` MuJoCo holds ctypes function pointers (native code, no Python
    trampoline); outside, nothing, also after an exception."""
    d = mujoco.MjData(km.model)
    initial_state(km, d, 0.3, 0.3)
    with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=True) as plugin:
        assert isinstance(plugin, fp.FastHydraulicPlugin)
        assert isinstance(mujoco.get_mjcb_act_dyn(), ctypes._CFuncPtr)
        assert isinstance(mujoco.get_mjcb_act_bias(), ctypes._CFuncPtr)
    assert mujoco.get_mjcb_act_dyn() is None and mujoco.get_mjcb_act_bias() is None
    with pytest.raises(KeyError):
        with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=True):
            raise KeyError("boom")
    assert mujoco.get_mjcb_act_dyn() is None and mujoco.get_mjcb_act_bias() is None


@pytest.mark.parametrize("fast", [False, pytest.param(True, marks=needs_numba)])
def test_unbound_mjdata_gets_no_hydraulics_and_is_reported(km, fast):
    """Stepping an MjData no plugin is bound to, while a plugin is bound to another, applies
    no hydraulics to it (its pressures stay put; with actdim > 1 MuJoCo leaves act_dot to the
    callback), leaves the bound data correct, and leaving the ``with`` raises."""
    m = km.model
    d1, d2, ref = (mujoco.MjData(m) for _ in range(3))
    for d in (d1, d2, ref):
        initial_state(km, d, 0.3, 0.35)
        d.ctrl[km.plugin_ids.cylinder] = 0.2
    act0 = d2.act.copy()
    with pytest.raises(RuntimeError, match="no plugin is bound to"):
        with make_plugin(m, d1, km.hyd, km.plugin_ids, fast=fast) as plugin:
            mujoco.mj_step(m, d1, nstep=50)
            mujoco.mj_step(m, d2, nstep=10)
            assert plugin.foreign_calls == 30  # per step: act_dyn(cylinder) + act_bias ×2
    assert np.array_equal(d2.act, act0)
    with make_plugin(m, ref, km.hyd, km.plugin_ids, fast=fast):
        mujoco.mj_step(m, ref, nstep=50)
    assert np.array_equal(d1.act, ref.act) and np.array_equal(d1.qpos, ref.qpos)
    assert mujoco.get_mjcb_act_dyn() is None


@needs_numba
def test_compiling_a_model_inside_the_fast_plugin_is_reported(fp, km):
    """MuJoCo calls the callbacks while compiling (docs/notes.md §3): a raw MuJoCo compile
    inside a plugin's ``with`` is reported when it ends (those calls are for an unbound
    mjData); exo_mj.model's own loading is not, since it applies no hydraulics either way."""
    d = mujoco.MjData(km.model)
    initial_state(km, d, 0.3, 0.3)
    with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=True) as plugin:
        load_model(payload_kg=0.5)
        assert plugin.foreign_calls == 0
    with pytest.raises(RuntimeError, match="compile models"):
        with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=True):
            mujoco.MjModel.from_xml_path(str(km.path))


@pytest.mark.parametrize("second_fast", [False, pytest.param(True, marks=needs_numba)])
def test_one_plugin_per_mjdata_and_one_kind_per_process(km, second_fast):
    """A second plugin for the same MjData is refused, and so is a plugin of the other kind
    while one is bound (MuJoCo holds one callback); a second MjData of the same kind is fine."""
    d, other = mujoco.MjData(km.model), mujoco.MjData(km.model)
    with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=second_fast):
        with pytest.raises(RuntimeError, match="already bound to this MjData"):
            with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=second_fast):
                pass
        with make_plugin(km.model, other, km.hyd, km.plugin_ids, fast=second_fast):
            pass
    if jit.numba_available():
        with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=not second_fast):
            with pytest.raises(RuntimeError, match="one kind at a time"):
                with make_plugin(km.model, other, km.hyd, km.plugin_ids, fast=second_fast):
                    pass
    assert mujoco.get_mjcb_act_dyn() is None and hy.HydraulicPlugin.bound_count() == 0


# -- selection and start-up -------------------------------------------------------------------
def test_make_plugin_selection(km, monkeypatch):
    d = mujoco.MjData(km.model)
    assert type(make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=False)) is hy.HydraulicPlugin
    if jit.numba_available():
        from exo_mj.fastpath import FastHydraulicPlugin

        assert type(make_plugin(km.model, d, km.hyd, km.plugin_ids)) is FastHydraulicPlugin
    monkeypatch.setattr(jit, "numba_available", lambda: False)
    assert type(make_plugin(km.model, d, km.hyd, km.plugin_ids)) is hy.HydraulicPlugin
    with pytest.raises(ImportError, match=r"exo-mj\[fast\]"):
        make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=True)


def test_python_path_does_not_import_numba():
    """The readable path (and the bench module) run without numba ever being imported."""
    code = (
        "import sys, mujoco\n"
        "from exo_mj.model import load_model\n"
        "from exo_mj.model import make_plugin\n"
        "from exo_mj.sim import initial_state\n"
        "import exo_mj.bench\n"
        "km = load_model(); d = mujoco.MjData(km.model); initial_state(km, d, 0.3, 0.3)\n"
        "with make_plugin(km.model, d, km.hyd, km.plugin_ids, fast=False):\n"
        "    mujoco.mj_step(km.model, d, nstep=10)\n"
        "assert 'numba' not in sys.modules and 'llvmlite' not in sys.modules, 'numba was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


#: What a fresh process loads, and the cache hits (and misses) it must print.
_CACHED = {
    "plugin callbacks": (
        "import exo_mj.fastpath as f\ncb = f.callbacks(); print(cb.act_dyn.cache_hits, cb.act_bias.cache_hits)\n",
        ["1", "1"],
    ),
    "fused controller": (
        "import exo_mj.control.native as n\n"
        "n.warm_up()\n"
        "print(*(sum(getattr(f.stats, k).values()) for f in (n.cascade_arc, n.cascade_pid)"
        " for k in ('cache_hits', 'cache_misses')))\n",
        ["1", "0", "1", "0"],
    ),
}


@needs_numba
@pytest.mark.parametrize("what", sorted(_CACHED))
def test_second_process_loads_native_code_from_cache(fp, what):
    """Start-up: once compiled (by the fixture and here), a fresh process loads the native
    plugin's callbacks and the fused controller from numba's on-disk cache, compiling nothing."""
    from exo_mj.control import native

    native.warm_up()
    code, expected = _CACHED[what]
    res = subprocess.run(
        [sys.executable, "-c", "import warnings; warnings.simplefilter('error')\n" + code],
        capture_output=True,
        text=True,
    )
    if "cannot cache" in res.stderr:
        pytest.skip("no writable numba cache directory on this machine")
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == expected


def _digest_of_module(directory, source: str) -> int:
    """jit.code_digest of the functions ``f`` and ``g`` of a module ``kernels`` written from ``source``."""
    import importlib.util

    directory.mkdir()
    path = directory / "kernels.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("kernels", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return jit.code_digest((mod.f, mod.g))


_KERNEL_SOURCE = '''
SCALE = 2.0


def f(x, p):
    """The kernel."""
    return SCALE * g(x) + p[0]  # a comment


def g(x):
    return x * x
'''


@pytest.mark.parametrize(
    ("edit", "recompiles"),
    [
        (("The kernel.", "The kernel, documented at length."), False),
        (("# a comment", "# another comment"), False),
        (("\ndef f", "\n\n# a note on f\ndef f"), False),
        (("+ p[0]", "- p[0]"), True),
        (("x * x", "x * x * x"), True),
        (("SCALE = 2.0", "SCALE = 3.0"), True),  # numba freezes module constants into the code
    ],
)
def test_native_cache_key_follows_the_compiled_code_only(tmp_path, edit, recompiles):
    """The key the native wrappers close over (numba's cache key) changes with the code of the
    compiled functions and the constants they read, not with docstrings, comments or layout."""
    before = _digest_of_module(tmp_path / "before", _KERNEL_SOURCE)
    after = _digest_of_module(tmp_path / "after", _KERNEL_SOURCE.replace(*edit))
    assert _KERNEL_SOURCE.replace(*edit) != _KERNEL_SOURCE
    assert (after != before) is recompiles


def test_param_vector_follows_field_order(km):
    """The I_* indices name the HydraulicParams fields (the kernels' parameter layout)."""
    vec = hy.param_vector(km.hyd)
    assert len(vec) == hy.N_PARAMS
    for i, name in enumerate(hy.PARAM_FIELDS):
        assert getattr(hy, f"I_{name.upper()}") == i
        assert vec[i] == getattr(km.hyd, name)
    assert hy.param_vector(km.hyd) is vec
    assert math.isfinite(hy.cylinder_torque_nm(1e6, 2e6, km.hyd))


def test_bench_reports_fast_path_keys():
    """Structure only (speeds are measured by ``exo-mj bench``, never asserted)."""
    from exo_mj.bench import run_bench

    out = run_bench(seconds=0.1, repeats=1, startup=False, sweep_runs=0)
    for key in ("raw_us_per_step", "plant_us_per_step", "closed_loop_us_per_step", "closed_loop_py_us_per_step"):
        assert out[key] > 0
    assert out["closed_loop_vs_raw"] == pytest.approx(out["closed_loop_us_per_step"] / out["raw_us_per_step"])
    assert out["recording_overhead"] > -1.0
    if jit.numba_available():
        assert out["fast_plant_us_per_step"] > 0 and out["plugin"].startswith("native")
    else:
        assert math.isnan(out["fast_plant_us_per_step"])
