"""The claims study: Latin-hypercube design, the claims' predicates, resume, outputs, bad input."""

from __future__ import annotations

import json
import math
from concurrent.futures import Future

import numpy as np
import pytest

from exo_mj import claims as cl
from exo_mj.cli import main
from exo_mj.params import ParameterError

FARC = ["--claims", "farc_vs_fdrc"]  # two runs per sample: the cheapest claim to simulate


def test_latin_hypercube_respects_ranges_and_strata():
    """Every value lies in its range; every continuous quantity has exactly one sample in each
    of the n equal strata of its (log or linear) range, the Latin-hypercube property; the
    integer one takes only its whole values; the design is seeded."""
    params = cl.parameters_with({"bulk_modulus_pa": (6e8, 1e9)})
    n = 24
    samples = cl.draw_samples(n, params, seed=3)
    assert [s["sample"] for s in samples] == list(range(n))
    assert samples == cl.draw_samples(n, params, seed=3) and samples != cl.draw_samples(n, params, seed=4)
    for p in params:
        x = np.array([s[p.name] for s in samples], dtype=float)
        assert np.all((x >= p.lo) & (x <= p.hi)), p.name
        if p.integer:
            assert set(x) <= set(range(int(p.lo), int(p.hi) + 1))
            continue
        frac = (np.log(x / p.lo) / math.log(p.hi / p.lo)) if p.log else (x - p.lo) / (p.hi - p.lo)
        assert sorted(np.floor(frac * n).astype(int)) == list(range(n)), p.name


@pytest.mark.parametrize(
    "ranges, message",
    [
        ({"bulk_modulus_pa": (1e9, 5e8)}, "inverted"),
        ({"bulk_modulus_pa": (7e8, 7e8)}, "empty"),
        ({"coulomb_nm": (0.0, 1.0)}, "log-scale"),
        ({"flux_capacitance": (0.0, 1.0)}, "unknown parameter"),
        ({"delay_samples": (0.0, 1.5)}, "whole numbers"),
    ],
)
def test_bad_ranges_are_refused(ranges, message):
    with pytest.raises(ParameterError, match=message):
        cl.parameters_with(ranges)


def _claim(cid: str) -> cl.Claim:
    return next(c for c in cl.CLAIMS if c.id == cid)


def _rows(metric: str, values: dict[str, float], flagged: set[str] = frozenset()) -> dict[str, dict]:
    return {k: {"status": "completed", metric: v, "flagged": k in flagged} for k, v in values.items()}


@pytest.mark.parametrize(
    "cid, values, holds",
    [
        ("set1_ranking", {"set1_c1": 0.01, "set1_c2": 0.004, "set1_c3": 0.001}, True),
        ("set1_ranking", {"set1_c1": 0.01, "set1_c2": 0.012, "set1_c3": 0.001}, False),
        ("set1_arc_drc_vs_pid", {"set1_c1": 0.01, "set1_c2": 0.0045, "set1_c3": 0.001}, True),
        ("set1_arc_drc_vs_pid", {"set1_c1": 0.01, "set1_c2": 0.006, "set1_c3": 0.001}, False),
        ("farc_vs_fdrc", {"set2_fdrc_c1": 1.7, "set2_farc_c1": 1.1}, True),
        ("farc_vs_fdrc", {"set2_fdrc_c1": 1.0, "set2_farc_c1": 1.1}, False),
        ("set3_c3_lowest", {"set2_farc_c1": 1.2, "set3_farc_c2": 1.1, "set3_farc_c3": 1.05}, True),
        ("set3_c3_lowest", {"set2_farc_c1": 1.2, "set3_farc_c2": 1.0, "set3_farc_c3": 1.05}, False),
        ("set4_near_set3", {"set3_farc_c3": 1.0, "set4_farc_c3": 1.09}, True),
        ("set4_near_set3", {"set3_farc_c3": 1.0, "set4_farc_c3": 0.89}, False),
    ],
)
def test_claim_predicates_on_synthetic_numbers(cid, values, holds):
    """Each margin is positive exactly where the statement is true of the numbers."""
    c = _claim(cid)
    state, m = cl.claim_margins(c, _rows(c.metric, values))
    assert state == "ok" and (m > 0) == holds


def test_loops_similar_margin_and_states():
    """loops_similar holds with both sets within 15 % and fails when one set spreads 20 %; a
    flagged run makes the sample "flagged", a missing or failed run "failed"."""
    c = _claim("loops_similar")
    base = {k: 1.0 for k in c.runs}
    assert cl.claim_margins(c, _rows(c.metric, {**base, "set4_farc_c2": 1.12}))[1] == pytest.approx(
        math.log(1.15) - math.log(1.12)
    )
    assert cl.claim_margins(c, _rows(c.metric, {**base, "set4_farc_c2": 1.2}))[1] < 0
    assert cl.claim_margins(c, _rows(c.metric, base, flagged={"set3_farc_c2"}))[0] == "flagged"
    rows = _rows(c.metric, base)
    rows["set2_farc_c1"]["status"] = "failed"
    assert cl.claim_margins(c, rows)[0] == "failed"
    del rows["set2_farc_c1"]
    assert cl.claim_margins(c, rows)[0] == "failed"


def test_evaluate_counts_fractions_and_drivers():
    """On synthetic samples where FARC/FDRC depends on one quantity only, that quantity is the
    top driver with ρ = +1; the fraction and its Wilson interval count the unflagged samples."""
    params = cl.parameters_with()
    samples = cl.draw_samples(30, params, seed=0)
    rows = []
    for s in samples:
        farc = 1.0 + (s["interface_stiffness_nm_rad"] - 40.0) / 100.0  # FDRC = 1.3: holds below K = 70
        flagged = s["sample"] < 4
        rows += [
            {"sample": s["sample"], "run": "set2_fdrc_c1", "status": "completed", "f_hm_nrms": 1.3, "flagged": flagged},
            {"sample": s["sample"], "run": "set2_farc_c1", "status": "completed", "f_hm_nrms": farc, "flagged": False},
        ]
    (res,) = cl.evaluate([_claim("farc_vs_fdrc")], samples, rows)
    used = [s for s in samples if s["sample"] >= 4]
    holds = sum(s["interface_stiffness_nm_rad"] < 70.0 for s in used)
    assert res["n_flagged"] == 4 and res["n_runs"] == 26 and res["n_failed"] == 0
    assert res["holds_fraction"] == pytest.approx(holds / 26)
    assert res["ci95"][0] < res["holds_fraction"] < res["ci95"][1]
    assert res["drivers"][0]["parameter"] == "interface_stiffness_nm_rad"
    assert res["drivers"][0]["spearman"] == pytest.approx(-1.0)


class _InProcess:
    """An Executor (exo_mj.parallel) that runs each job at submit, in this process: the resume
    test then pays no worker start-up."""

    def submit(self, fn, /, *args):
        fut = Future()
        fut.set_result(fn(*args))
        return fut

    def capacity(self) -> int:
        return 1

    def wait_any(self, futures):
        return list(futures)  # all done at submit

    def as_completed(self, futures):
        return iter(list(futures))

    def interrupt(self, futures):
        return iter(list(futures))

    def run_fault(self, exc):
        return False

    def close(self, *, cancel=False):
        pass

    def describe(self):
        return "this process"


def test_claims_end_to_end(tmp_path, capsys):
    """`claims --runs 4 --duration 2`: claims.json is the list of claims with the required keys,
    claims.md and claims.png exist, runs.jsonl has one line per (sample, run) it needs."""
    out = tmp_path / "claims"
    argv = ["claims", "--runs", "4", "--duration", "2", "--workers", "2", *FARC, "--out", str(out)]
    assert main(argv) == 0
    res = json.loads((out / "claims.json").read_text())
    assert isinstance(res, list) and [r["id"] for r in res] == ["farc_vs_fdrc"]
    for key in ("id", "statement", "holds_fraction", "ci95", "n_runs", "n_flagged", "drivers"):
        assert key in res[0]
    assert res[0]["n_runs"] + res[0]["n_flagged"] + res[0]["n_failed"] == 4
    assert (out / "claims.md").is_file() and (out / "claims.png").stat().st_size > 0
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert sorted((json.loads(x)["sample"], json.loads(x)["run"]) for x in lines) == sorted(
        (s, r) for s in range(4) for r in ("set2_fdrc_c1", "set2_farc_c1")
    )
    assert "farc_vs_fdrc" in capsys.readouterr().out


def test_claims_resume_runs_only_the_missing_jobs(tmp_path):
    """After a kill (its trace: runs.jsonl with 3 whole lines and a torn fourth) the same study
    runs only the 5 missing jobs, drops the torn line, and gives the claims of an uninterrupted
    study; the same DIR with another design is refused."""
    kw = dict(runs=4, duration_s=1.0, claim_ids=["farc_vs_fdrc"], executor=_InProcess())
    full, part = tmp_path / "full", tmp_path / "part"
    ref = cl.run_claims(full, log=lambda m: None, **kw)
    lines = (full / cl.RUNS_JSONL).read_text().splitlines()
    part.mkdir()
    (part / cl.RUNS_JSONL).write_text("\n".join(lines[:3]) + "\n" + lines[3][:25])
    log: list[str] = []
    res = cl.run_claims(part, log=log.append, **kw)
    assert "3 already in" in log[0] and "5 to run" in log[0]
    assert sum("] sample " in m for m in log) == 5
    assert len((part / cl.RUNS_JSONL).read_text().splitlines()) == 8
    assert res["claims"] == ref["claims"]
    with pytest.raises(ParameterError, match="another design"):
        cl.run_claims(part, log=lambda m: None, **{**kw, "runs": 5})


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--runs", "0"], "--runs"),
        (["--range", "bulk_modulus_pa=1e9:5e8"], "inverted"),
        (["--range", "bulk_modulus_pa=7e8:7e8"], "empty"),
        (["--range", "bulk_modulus_pa"], "NAME=LO:HI"),
        (["--claims", "set1_ranking,moon_landing"], "unknown claim"),
        (["--workers", "2", "--scheduler", "tcp://x:1"], "not allowed"),
    ],
)
def test_claims_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, message):
    try:
        code = main(["claims", *extra, "--out", str(tmp_path / "x")])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
