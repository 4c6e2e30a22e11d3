"""The fused cascade (Python and numba-compiled) against the generic composition of the
components' step methods: the same commands, diagnostics and states, bit for bit (tolerance
0), over every built-in combination and option, on synthetic measurement streams that reach
the saturation and projection branches."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exo_mj.control import CascadeController, make_controller
from exo_mj.control.cascade import DIAGNOSTIC_NAMES
from exo_mj.hydraulics import numba_available
from exo_mj.measurement import Measurement
from exo_mj.model import load_model

HYD = load_model().hyd
MODES = [dict(fused=True, native=False)] + ([dict(fused=True, native=True)] if numba_available() else [])

VARIANTS = [
    ("farc", "c3", {}),
    ("farc", "c2", {}),
    ("fdrc", "c1", {}),
    ("farc", "c1", {"ki_per_rad_s": 5.0, "kd_s_per_rad": 0.02}),
    ("farc", "c3", {"g1": 1e-4, "g2": 1e-9, "gamma_theta1_per_rad2_s2": 2.0}),
    ("farc", "c3", {"robust1": "smooth", "eps1_n2m2s": 1e4, "delta1_nm": 2.0,
                    "robust2": "smooth", "eps2_rad2_per_s": 0.05, "delta2_rad_s": 0.05}),
    ("farc", "c3", {"alpha1_min_rad": -0.2, "alpha1_max_rad": 0.3}),
]  # fmt: skip


def _stream(n: int = 600, seed: int = 3) -> list[Measurement]:
    """Measurements that swing the knee, the torque and the pressures over wide ranges
    (large torques saturate the valve; the pressures cross the orifice floors)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    q = 0.5 + 0.6 * np.sin(1.3 * t) + 0.01 * rng.standard_normal(n)
    qd = np.gradient(q, t)
    f = 3.0 * np.sin(2.1 * t) + 8.0 * (np.abs(np.sin(0.4 * t)) > 0.95) + 0.2 * rng.standard_normal(n)
    p1 = 2.3e6 + 2.3e6 * np.sin(0.9 * t)
    p2 = 2.3e6 - 2.2e6 * np.cos(0.7 * t)
    return [Measurement(*map(float, row)) for row in zip(t, q, qd, f, p1, p2)]


def _run(ctrl) -> tuple[list[float], list[dict[str, float]], list]:
    stream = _stream()
    ctrl.reset(stream[0])
    us, diags, states = [], [], []
    for m in stream:
        us.append(ctrl.update(m))
        diags.append(ctrl.diagnostics())
        states.append(ctrl.state)
    return us, diags, states


@pytest.mark.parametrize("mode", MODES, ids=lambda m: "native" if m["native"] else "python")
@pytest.mark.parametrize("high,low,gains", VARIANTS, ids=[f"{h}-{lo}-{i}" for i, (h, lo, _) in enumerate(VARIANTS)])
def test_fused_cascade_equals_generic(high, low, gains, mode):
    generic = make_controller(high, low, HYD, fused=False, **gains)
    fused = make_controller(high, low, HYD, **mode, **gains)
    assert generic.fused == "generic" and fused.fused.startswith("fused")
    u_g, d_g, s_g = _run(generic)
    u_f, d_f, s_f = _run(fused)
    assert u_f == u_g
    assert s_f == s_g
    for a, b in zip(d_f, d_g):
        assert list(a) == list(DIAGNOSTIC_NAMES) == list(b)
        assert all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a.values(), b.values()))
    # The stream exercises the branches the fused law must get right.
    assert any(abs(d["u_raw"]) > 1.0 for d in d_g), "no saturated sample"
    assert any(abs(d["u_raw"]) < 1.0 for d in d_g), "no unsaturated sample"


def test_fused_is_the_default_and_generic_remains_for_other_components():
    ctrl = make_controller("farc", "c3", HYD)
    assert ctrl.fused == ("fused (native)" if numba_available() else "fused (python)")

    class MyLoop(type(ctrl.motion_loop)):  # a subclass may change step: generic path
        pass

    sub = CascadeController(ctrl.force_loop, ctrl.reference_filter, MyLoop(ctrl.motion_loop.nominal))
    assert sub.fused == "generic"
    with pytest.raises(RuntimeError, match="before reset"):
        make_controller("farc", "c1", HYD, native=False).update(_stream(2)[0])
