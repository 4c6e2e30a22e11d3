"""Work-precision diagram and sweep memory (exo_mj.precision)."""

from __future__ import annotations

import math

import pytest
from test_plant import _radau_error

from exo_mj import precision as P
from exo_mj.experiments import TABLE1, configure
from exo_mj.model import load_model
from exo_mj.params import ParameterError
from exo_mj.runner import RerunSink, run_experiment


def test_plant_error_equals_the_independent_radau_check():
    """exo_mj.precision integrates the library's Eq. 1 (hydraulics.eq1_rhs); tests/test_plant.py
    integrates its own transcription of the paper's equation.  Same sequence, same plant: the
    errors must agree to 1e-4 relative (two Radau runs at rtol 1e-9; the plant's error is
    ≥ 1e-4 Ps, so the solvers' differences are far below it)."""
    dq_test, dp_test = _radau_error(5e-4)
    dp, dq = P.plant_error(5e-4)
    assert dp == pytest.approx(dp_test, rel=1e-4)
    assert dq == pytest.approx(dq_test, rel=1e-4)


def test_plant_error_grows_with_the_step():
    """Doubling the step from 0.5 to 1 ms and from 1 to 2 ms must increase the pressure and angle
    errors at least 1.5-fold: the step converges.  (It is second order for smooth flows; the
    pure orifice root of Eq. 1 has no derivative at Δp = 0, which the sequence crosses, so the
    ratios lie between first and above second order, 2.0–7.5 when measured.)"""
    ref = P.eq1_reference()
    errs = [P.plant_error(dt, ref) for dt in (5e-4, 1e-3, 2e-3)]
    for fine, coarse in zip(errs, errs[1:]):
        for f, c in zip(fine, coarse):
            assert c > 1.5 * f


@pytest.mark.parametrize("dt", [3e-3, 0.02, 0.0])
def test_model_with_step_rejects_a_step_that_does_not_divide_the_sample(dt):
    with pytest.raises(ParameterError):
        P.model_with_step(dt, load_model)


def test_model_with_step_edits_only_the_copy():
    base = load_model().dt_s
    new = 1e-3 if base != 1e-3 else 5e-4
    km = P.model_with_step(new, load_model)
    assert km.dt_s == new
    assert load_model().dt_s == base  # the file and later loads keep their step


def test_table1_indices_equal_the_table1_runs(tmp_path):
    """At the model's own step the precision runs are exactly exo-mj table1's rows (same
    configuration, seed and loop): equal bit for bit, for a row with each high-level loop."""
    km = load_model()
    got, status = P.table1_indices(km.dt_s, duration_s=1.0)
    assert status == "ok" and set(got) == {r.key for r in TABLE1}
    for row in (TABLE1[0], TABLE1[3]):
        cfg = configure(row.experiment, high=row.high, low=row.low, payload_kg=row.payload_kg, duration_s=1.0)
        res = run_experiment(cfg, out_dir=tmp_path / row.key, sink=RerunSink(enabled=False))
        assert got[row.key] == res["metrics"]["f_hm_nrms"]


def test_work_precision_points_and_selection():
    res = P.work_precision((5e-4, 2.5e-4), table1_duration_s=1.0, cost_seconds=0.2, cost_repeats=1)
    assert [r.dt_s for r in res] == [2.5e-4, 5e-4]  # finest first
    assert res[0].table1_max_rel_change == 0.0  # the reference itself
    assert res[1].max_dp_frac_ps > res[0].max_dp_frac_ps > 0
    assert all(r.us_per_sim_s > 0 and r.status == "ok" for r in res)
    d = res[1].to_dict()
    assert {"dt_s", "max_dp_frac_ps", "max_dq_rad", "table1_max_rel_change", "us_per_sim_s"} <= set(d)


def test_work_precision_over_several_seeds_takes_the_worst_seed():
    """With seeds (0, 1) each seed is compared with itself at the finest step: the reported change
    of a row is the larger of the two single-seed changes (exactly), the seed mean their average."""
    steps = (5e-4, 2.5e-4)
    kw = dict(table1_duration_s=1.0, cost_seconds=0.05, cost_repeats=1)
    both = P.work_precision(steps, seeds=(0, 1), **kw)[1]
    one = [P.work_precision(steps, seed=s, **kw)[1] for s in (0, 1)]
    assert both.table1_seeds == (0, 1) and both.table1_nrms == one[0].table1_nrms
    for k, v in both.table1_rel_change.items():
        assert v == max(one[0].table1_rel_change[k], one[1].table1_rel_change[k])
        assert abs(both.table1_mean_rel_change[k]) <= v + 1e-15
    assert both.table1_max_rel_change == max(r.table1_max_rel_change for r in one)
    with pytest.raises(P.ParameterError, match="seeds"):
        P.work_precision(steps, seeds=(0, 0), **kw)


def _point(dt, dp, t1, status="ok"):
    return P.StepResult(dt, dp, 0.0, t1, 1.0, {}, {}, status)


def test_select_step_takes_the_largest_step_meeting_both_bounds():
    pts = [_point(1e-4, 1e-3, 0.0), _point(5e-4, 5e-3, 0.004), _point(1e-3, 0.009, 0.006), _point(2e-3, 0.02, 0.001)]
    assert P.select_step(pts) == 5e-4  # 1 ms fails Table 1, 2 ms the pressure
    pts[2] = _point(1e-3, 0.009, 0.005)
    assert P.select_step(pts) == 1e-3  # "within 0.5 %" includes 0.5 %
    assert math.isnan(P.select_step([_point(1e-4, 0.02, 0.0), _point(5e-4, 0.001, 0.0, "diverged")]))


def test_sweep_peak_rss_reports_a_finished_sweep():
    r = P.sweep_peak_rss(3, duration_s=0.2, workers=1)
    assert r["runs"] == 3 and r["failed"] == 0
    # A Python process with numpy, scipy and mujoco loaded holds tens of MiB at least.
    assert 20 < r["parent_peak_rss_mib"] < 4096 and 20 < r["worker_peak_rss_mib"] < 4096


def test_bench_precision_fields_and_cli_block(tmp_path, capsys):
    """The bench's work-precision fields are JSON-ready and the CLI block prints the table,
    the selected step and writes the figure."""
    import argparse
    import json

    from exo_mj.bench import work_precision_fields
    from exo_mj.cli import _bench_precision

    out = work_precision_fields(table1_duration_s=0.5, steps_s=(1e-3, 5e-4))
    out = json.loads(json.dumps(out))  # what --json writes and reads back
    assert [p["dt_s"] for p in out["work_precision"]] == [5e-4, 1e-3]
    assert out["work_precision_table1_floor"] >= 0.0
    fig = tmp_path / "wp.png"
    _bench_precision(argparse.Namespace(precision_figure=fig), out)
    text = capsys.readouterr().out
    assert "| 0.5 |" in text and "| 1 |" in text and "largest step with" in text
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return
    assert fig.stat().st_size > 10_000
