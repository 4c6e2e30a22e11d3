"""Every closed-loop run starts settled (exo_mj.sim.SETTLE_S): no start transient.

Acceptance: in every Set2–Set4 run, max |F_hm| over t < 1 s is no larger than max |F_hm| over
t ≥ 1 s.  Checked on the seven rows of Table 1 at their full 40 s and on the other two human
motions; exact comparison (no tolerance: the criterion is an inequality on recorded samples).
"""

from __future__ import annotations

import numpy as np
import pytest

from exo_mj.experiments import TABLE1, build_experiment, configure
from exo_mj.sim import SETTLE_S, simulate

CASES = [(r.experiment, r.high, r.low, "smooth_random") for r in TABLE1] + [
    ("set3", "farc", "c3", "sum_of_sines"),
    ("set4", "farc", "c1", "point_to_point"),
]


def _run(experiment, high, low, human_kind, settle_s=SETTLE_S):
    cfg = configure(experiment, high=high, low=low, human_kind=human_kind)
    km, controller, human = build_experiment(cfg)
    res = simulate(km, controller, human, duration_s=cfg.duration_s, record_poses=False, settle_s=settle_s)
    assert res.status == "completed", res.message
    return res


@pytest.mark.parametrize(("experiment", "high", "low", "human_kind"), CASES)
def test_no_start_transient(experiment, high, low, human_kind):
    res = _run(experiment, high, low, human_kind)
    tr = res.trajectory
    t, f = tr["t_s"], np.abs(tr["f_hm"])
    assert f[t < 1.0].max() <= f[t >= 1.0].max()
    assert res.settle_s == pytest.approx(SETTLE_S)


def test_settled_state_is_an_equilibrium():
    """At t = 0 the knee rests at the human's angle and the chamber pressures hold it.  It is
    not exactly still: sensor noise and the 4096-count encoder keep the loop dithering by a few
    hundredths of a rad/s, so the bounds are: |q(0) − q_h(0)| < 2 mrad (an interaction torque
    below 0.1 N·m), |q̇(0)| < 0.05 rad/s (a third of the human's rms speed) and a pressure
    change below 1 % of Ps over the first sample."""
    res = _run("set3", "farc", "c3", "smooth_random")
    tr = res.trajectory
    assert abs(tr["q_rad"][0] - tr["qh_rad"][0]) < 2e-3
    assert abs(tr["qdot_rad_s"][0]) < 0.05
    ps = 4.6e6
    assert abs(tr["p1_pa"][1] - tr["p1_pa"][0]) < 0.01 * ps
    assert abs(tr["p2_pa"][1] - tr["p2_pa"][0]) < 0.01 * ps


def test_settle_zero_starts_from_the_holding_pressures():
    """settle_s = 0 keeps the old start: t_0 = 0 and the static holding state."""
    res = _run("set3", "farc", "c3", "smooth_random", settle_s=0.0)
    assert res.settle_s == 0.0
    assert res.trajectory["t_s"][0] == 0.0
    assert res.trajectory["qdot_rad_s"][0] == 0.0
