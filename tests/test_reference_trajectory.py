"""Short closed-loop runs against reference trajectories stored in tests/data.

The references are Set3 FARC+C3 on the default model, human seed 0, sensor seed 0: 2 s with
no command delay, and 1 s with one sample of delay.  They were last written when the default
rig moved to the data-sheet valve, the low-level gains to the oil-column limit and runs to a
settled start; every column must match to the last bit (tolerance 0): the run is deterministic,
and a refactoring changes no floating-point operation.  A deliberate change of physics, control
or sensors changes them;
then regenerate with ``python tests/test_reference_trajectory.py`` and say why in the commit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exo_mj.experiments import configure
from exo_mj.hydraulics import native_usable
from exo_mj.record import read_timeseries_csv, write_timeseries_csv
from exo_mj.runner import build_experiment
from exo_mj.sim import simulate

DATA = Path(__file__).resolve().parent / "data"
CASES = {  # file name: (duration [s], delay_samples)
    "set3_farc_c3_2s_seed0.csv": (2.0, 0),
    "set3_farc_c3_1s_seed0_delay1.csv": (1.0, 1),
}


def run_case(duration_s: float, delay_samples: int, native_plugin: bool | None = None):
    km, controller, human = build_experiment(configure("set3", duration_s=duration_s))
    return simulate(
        km,
        controller,
        human,
        duration_s=duration_s,
        seed=0,
        delay_samples=delay_samples,
        native_plugin=native_plugin,
    )


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


PLUGINS = [False, True] if native_usable() else [False]


@pytest.mark.parametrize("native_plugin", PLUGINS, ids=lambda n: "native" if n else "python")
@pytest.mark.parametrize("name", sorted(CASES))
def test_run_matches_stored_reference_bit_for_bit(name, native_plugin):
    ref = read_timeseries_csv(DATA / name)
    res = run_case(*CASES[name], native_plugin=native_plugin)
    assert res.status == "completed", res.message
    cols = res.trajectory.columns
    assert set(cols) == set(ref)
    for c in ref:
        np.testing.assert_array_equal(_bits(cols[c]), _bits(ref[c]), err_msg=c)


if __name__ == "__main__":
    for file_name, case in CASES.items():
        write_timeseries_csv(run_case(*case).trajectory, DATA / file_name)
        print("wrote", DATA / file_name)
