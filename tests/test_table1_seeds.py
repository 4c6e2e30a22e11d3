"""Table 1 over several human-motion seeds: paired statistics, outputs, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from exo_mj.cli import main
from exo_mj.experiments import TABLE1
from exo_mj.stats import paired_log_ratio
from exo_mj.table1 import BASELINE_KEY, row_statistics


def _fake_runs(values: dict[str, list[float]], seeds: list[int], status: str = "completed") -> dict:
    return {(k, s): {"sim_nrms": v[i], "status": status} for k, v in values.items() for i, s in enumerate(seeds)}


def test_paired_ratio_is_a_t_interval_on_log_ratios():
    """The ratio is the geometric mean of the per-seed ratios and its interval scipy's one-sample
    t-interval of their logs, exponentiated (to 1e-12); a shared seed-to-seed factor cancels
    exactly, so a constant ratio has a zero-width interval even when the values spread."""
    rng = np.random.default_rng(1)
    b = rng.uniform(1.0, 2.0, 8)
    a = b * rng.uniform(0.6, 0.7, 8)
    pr = paired_log_ratio(a, b)
    d = np.log(a / b)
    ci = stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
    assert pr.ratio == pytest.approx(math.exp(d.mean()), rel=1e-12)
    assert (pr.lo, pr.hi) == pytest.approx((math.exp(ci.low), math.exp(ci.high)), rel=1e-12)
    assert pr.significant and pr.n == 8
    const = paired_log_ratio(0.5 * b, b)
    assert const.ratio == pytest.approx(0.5) and const.hi - const.lo == pytest.approx(0.0, abs=1e-12)
    one = paired_log_ratio([1.0], [2.0])
    assert one.ratio == 0.5 and math.isnan(one.lo) and not one.significant


def test_row_statistics_pairs_rows_and_drops_failed_seeds():
    """Rows whose per-seed ratio to FDRC+C1 is constant get that ratio with a zero-width interval;
    rows that differ by noise around 1 are not significant; a failed run removes that seed from
    the row's count and from the pairs it is in, not from the other rows."""
    seeds = [0, 1, 2, 3]
    base = [1.6, 1.8, 1.7, 2.0]
    rng = np.random.default_rng(0)
    values = {row.key: [b * 0.65 for b in base] for row in TABLE1}
    values[BASELINE_KEY] = base
    values["set3_farc_c3"] = [v * f for v, f in zip(values["set3_farc_c2"], 1 + 0.01 * rng.standard_normal(4))]
    runs = _fake_runs(values, seeds)
    runs[("set4_farc_c1", 2)]["status"] = "failed"
    st, comp = row_statistics(runs, seeds)
    assert st[BASELINE_KEY]["ratio_to_fdrc_c1"] == pytest.approx(1.0)
    assert st["set2_farc_c1"]["ratio_to_fdrc_c1"] == pytest.approx(0.65)
    assert st["set2_farc_c1"]["ratio_to_fdrc_c1_ci95"] == pytest.approx([0.65, 0.65])
    assert st["set2_farc_c1"]["sim_nrms_mean"] == pytest.approx(np.mean(base) * 0.65)
    assert st["set2_farc_c1"]["sim_nrms_sd"] == pytest.approx(np.std(base, ddof=1) * 0.65)
    assert st["set4_farc_c1"]["n_seeds"] == 3 and st["set2_farc_c1"]["n_seeds"] == 4
    by_pair = {(c["a"], c["b"]): c for c in comp}
    assert len(comp) == len(TABLE1) * (len(TABLE1) - 1) // 2
    assert by_pair[(BASELINE_KEY, "set2_farc_c1")]["significant"]
    assert not by_pair[("set3_farc_c2", "set3_farc_c3")]["significant"]
    assert by_pair[("set2_farc_c1", "set4_farc_c1")]["n_seeds"] == 3


def test_table1_seeds_end_to_end(tmp_path, capsys):
    """`table1 --seeds 2`: every row gains the seed statistics; the first seed's run is the one
    a one-seed table writes (same place, same recording, its index is the row's sim_nrms);
    the second seed's rows share one human motion (paired) and differ from the first seed's."""
    out = tmp_path / "t1"
    code = main(["table1", "--seeds", "2", "--duration", "0.5", "--workers", "2", "--out", str(out)])
    assert code == 0
    table = json.loads((out / "table1.json").read_text())
    assert table["seeds"] == [0, 1] and table["human_model"] == "motion"
    assert [r["key"] for r in table["rows"]] == [r.key for r in TABLE1]
    for r in table["rows"]:
        assert r["n_seeds"] == 2 and r["sim_nrms_per_seed"][0] == r["sim_nrms"]
        assert r["sim_nrms_mean"] == pytest.approx(np.mean(r["sim_nrms_per_seed"]), rel=1e-12)
        lo, hi = r["ratio_to_fdrc_c1_ci95"]
        assert lo <= r["ratio_to_fdrc_c1"] <= hi
        assert (out / f"{r['key']}.rrd").is_file()
    humans = {
        json.dumps(json.loads((out / "seed_1" / r.key / "result.json").read_text())["config"]["human"]) for r in TABLE1
    }
    first = json.loads((out / TABLE1[1].key / "result.json").read_text())["config"]["human"]
    assert len(humans) == 1 and json.dumps(first) not in humans
    assert "Paired comparisons" in (out / "table1.md").read_text()
    capsys.readouterr()


@pytest.mark.parametrize("argv", [["--seeds", "0"], ["--seeds", "-2"], ["--seeds", "two"]])
def test_table1_bad_seeds_is_one_line_exit_2(tmp_path, capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(["table1", *argv, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seeds" in err[0]


def test_table1_row_takes_the_human_model(tmp_path):
    """A Table 1 row run with the impedance human records it in its result.json; an unknown
    human model stops run_table1 before any run."""
    from exo_mj.params import ParameterError
    from exo_mj.table1 import _run_row, run_table1

    r = _run_row(TABLE1[3], str(tmp_path), None, 0.5, 0, None, "impedance", True)
    assert r["status"] == "completed"
    assert json.loads((tmp_path / TABLE1[3].key / "result.json").read_text())["config"]["human_model"] == "impedance"
    with pytest.raises(ParameterError, match="human model"):
        run_table1(tmp_path / "bad", human_model="spring")
