"""`exo-mj replay` starts settled: spool at u(0), chamber pressures at that spool's equilibrium."""

from __future__ import annotations

import numpy as np

from exo_mj.human import Hold
from exo_mj.model import load_model
from exo_mj.record import read_timeseries_csv
from exo_mj.rig import operating_point
from exo_mj.runner import RerunSink, ValveReplay, run_replay
from exo_mj.sim import simulate

# Over 0.2 s a settled start may drift only by integration round-off: 1e-6 rad is a thousandth
# of the default encoder's resolution, 10 Pa a millionth of the supply pressure.
Q_TOL_RAD = 1e-6
P_TOL_PA = 10.0


def test_replay_of_the_holding_command_stays_put(tmp_path):
    km = load_model(interface_stiffness_nm_rad=0.0)
    q0 = float(km.model.key_qpos[km.key_home][km.knee_qpos])
    u_hold, p1_hold, p2_hold = operating_point(km.hyd, km.mech.gravity_nm, km.mech.damping_nms, q0)
    valve = tmp_path / "v.csv"
    valve.write_text(f"t_s,u\n0,{u_hold!r}\n")
    res = run_replay(valve, out_dir=tmp_path / "o", duration_s=0.25, sink=RerunSink(enabled=False), detach_human=True)
    assert res["status"] == "completed"
    ts = read_timeseries_csv(tmp_path / "o" / "timeseries.csv")
    first = ts["t_s"] <= 0.2 + 1e-9
    assert abs(ts["q_rad"][0] - q0) < Q_TOL_RAD
    assert np.abs(ts["q_rad"][first] - q0).max() < Q_TOL_RAD
    # The start is the equilibrium of operating_point (same solver, same model): equal to 10 Pa.
    assert abs(ts["p1_pa"][0] - p1_hold) < P_TOL_PA and abs(ts["p2_pa"][0] - p2_hold) < P_TOL_PA
    for col in ("p1_pa", "p2_pa"):
        assert np.abs(ts[col][first] - ts[col][0]).max() < P_TOL_PA, col
    assert res["config"]["initial_spool"] == u_hold

    # The test can fail: the old start (holding pressures of a leak-free null, spool centred)
    # under the same command moves the pressures by far more than the tolerance.
    old = simulate(km, ValveReplay(np.array([0.0]), np.array([u_hold])), Hold(q0), duration_s=0.2, q0_rad=q0)
    p1 = old.trajectory.columns["p1_pa"]
    assert np.abs(p1 - p1[0]).max() > 100 * P_TOL_PA
