"""A sweep's TOML configuration (format: examples/README.md) and the typed runs it expands into.

TOML → :func:`parse_sweep` → :class:`SweepConfig` → :meth:`SweepConfig.runs` → :class:`RunSpec`
per run.  A run's id hashes its parameters, so the same sweep run again finds what is
already in ``results.csv`` and runs only the rest.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from ..experiments import EXPERIMENTS, SET1_ABSENT, configure
from ..human import HUMAN_MODELS
from ..params import ParameterError
from .names import (
    RUN_PARAMS,
    coerce,
    controller_gain_types,
    controller_label,
    is_plant_name,
    param_type,
    plant_names,
)

#: Largest sweep run without --allow-large, a guard against a grid far larger than meant:
#: every run's id is computed (twice: once to find what is done) before the first run starts.
#: Memory is not the limit: the parent holds a few 8-byte numbers per run (exo_mj.sweep.run).
MAX_RUNS = 100_000

_SWEEP_KEYS = ("experiment", "duration_s", "mode", "samples", "seed", "nominal", "save_runs", "human_model")
_SECTIONS = ("sweep", "grid", "random", "fixed")
_NOMINAL = ("baseline", "plant")


def run_id(params: Mapping[str, Any]) -> str:
    """Stable id of a run: the first 16 hex digits of sha256 of its parameters' canonical JSON."""
    text = json.dumps({k: v for k, v in params.items() if k != "run_id"}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one run of a sweep."""

    experiment: str
    duration_s: float
    high: str | None  #: None: the low-level loop alone (Set1)
    low: str
    human_seed: int
    noise_seed: int
    plant: Mapping[str, float] = field(default_factory=dict)  #: plant edits (names.is_plant_name)
    gains: Mapping[str, Any] = field(default_factory=dict)  #: controller overrides by field name
    nominal: str = "baseline"  #: the controller's NominalModel from the "baseline" model or the edited "plant"
    model_sha256: str = ""
    human_model: str = "motion"  #: exo_mj.human.HUMAN_MODELS
    #: θ̂(0) beliefs of an identified nominal.json (NominalModel overrides; sweep gains still
    #: override them) and that file's sha256 ("" = the paper's θ̂(0)).
    beliefs: Mapping[str, float] = field(default_factory=dict)
    nominal_sha256: str = ""
    nominal_path: str = ""  #: where that file was read (not part of the id: a copy is the same nominal)

    def params(self) -> dict[str, Any]:
        """The run's parameters as one flat dict, the one its id hashes: the run's own, then
        the plant and controller names sorted, then ``nominal`` and ``model_sha256``, then
        ``human_model`` unless it is the default "motion" and ``nominal_sha256`` only with an
        identified nominal file (so that the ids of existing sweeps stay as they were)."""
        human = {} if self.human_model == "motion" else {"human_model": self.human_model}
        extra = {"nominal_sha256": self.nominal_sha256} if self.nominal_sha256 else {}
        return {
            "experiment": self.experiment,
            "duration_s": self.duration_s,
            "high": self.high,
            "low": self.low,
            "human_seed": self.human_seed,
            "noise_seed": self.noise_seed,
            **dict(sorted({**self.plant, **self.gains}.items())),
            "nominal": self.nominal,
            "model_sha256": self.model_sha256,
            **human,
            **extra,
        }

    def nominal_source(self) -> Any:
        """result.json's ``controller.nominal_source``: "paper" or {"path", "sha256"} of the file."""
        return {"path": self.nominal_path, "sha256": self.nominal_sha256} if self.nominal_sha256 else "paper"

    @functools.cached_property
    def run_id(self) -> str:
        return run_id(self.params())

    def to_dict(self) -> dict[str, Any]:
        """``run_id`` followed by :meth:`params` (a results.csv row's parameter cells) and
        ``nominal_source``: "paper", or the sha256 of the identified nominal file."""
        return {"run_id": self.run_id, **self.params(), "nominal_source": self.nominal_sha256 or "paper"}


@dataclass(frozen=True)
class Dist:
    """A random-mode distribution: uniform, loguniform, integers (both ends inclusive) or choice."""

    kind: str
    low: float = math.nan
    high: float = math.nan
    choices: tuple = ()

    def sample(self, rng: np.random.Generator) -> Any:
        if self.kind == "choice":
            return self.choices[int(rng.integers(len(self.choices)))]
        if self.kind == "uniform":
            return float(rng.uniform(self.low, self.high))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
        return int(rng.integers(int(self.low), int(self.high) + 1))  # integers


@dataclass(frozen=True)
class SweepConfig:
    """A validated sweep (see examples/README.md for the TOML)."""

    experiment: str
    duration_s: float
    mode: str = "grid"  #: "grid": the cartesian product of [grid]; "random": samples × [grid]
    samples: int = 0
    seed: int = 0  #: random-mode sampler seed
    nominal: str = "baseline"  #: the controller's NominalModel from the "baseline" model or the edited "plant"
    save_runs: bool = False  #: also write DIR/runs/<run_id>/{result.json,timeseries.csv,run.rrd}
    human_model: str = "motion"  #: exo_mj.human.HUMAN_MODELS, for every run
    fixed: Mapping[str, Any] = field(default_factory=dict)
    grid: Mapping[str, tuple] = field(default_factory=dict)
    random: Mapping[str, Dist] = field(default_factory=dict)
    source: str = "<sweep>"

    @property
    def varied(self) -> tuple[str, ...]:
        """Names that change from run to run (grid first, then random)."""
        return tuple(self.grid) + tuple(self.random)

    def extra_names(self) -> list[str]:
        """Plant and controller names the sweep sets (the results.csv columns beyond the run's own)."""
        human = {"human_model"} if self.human_model != "motion" else set()
        return sorted((set(self.fixed) | set(self.grid) | set(self.random) | human) - set(RUN_PARAMS))

    def size(self) -> int:
        """The number of runs :meth:`runs` expands to before duplicates merge (computed, not built)."""
        n = math.prod(len(v) for v in self.grid.values())
        return n * self.samples if self.mode == "random" else n

    def runs(self, model_sha256: str) -> list[RunSpec]:
        """Every run, in submission order (duplicates merged): :meth:`iter_runs` as a list."""
        out: dict[str, RunSpec] = {}
        for spec in self.iter_runs(model_sha256):
            out.setdefault(spec.run_id, spec)
        return list(out.values())

    def iter_runs(self, model_sha256: str) -> Iterator[RunSpec]:
        """Every run, in submission order, built one at a time as the iterator is read; a run
        that two points of the sweep both give (e.g. a value listed twice) comes twice.

        Random mode draws sample i of parameter n from its own generator, seeded by
        (seed, i, crc32(n)): more samples keep the first ones, and adding a parameter leaves
        the other parameters' draws unchanged.
        """
        cfg = configure(self.experiment, duration_s=self.duration_s)  # the experiment's defaults
        for p in self._points():
            run = {**self.fixed, **p}
            human_seed = run.pop("human_seed", 0)
            yield RunSpec(
                experiment=self.experiment,
                duration_s=self.duration_s,
                high=run.pop("high", cfg.high),
                low=run.pop("low", cfg.low),
                human_seed=human_seed,
                noise_seed=run.pop("noise_seed", human_seed),  # as `exo-mj run --seed`
                plant={n: v for n, v in sorted(run.items()) if is_plant_name(n)},
                gains={n: v for n, v in sorted(run.items()) if not is_plant_name(n)},
                nominal=self.nominal,
                model_sha256=model_sha256,
                human_model=self.human_model,
            )

    def _points(self) -> Iterator[dict[str, Any]]:
        """The sweep's points (name → value): the [grid] product, or each random sample
        combined with every [grid] point (samples outermost)."""
        names = list(self.grid)
        if self.mode != "random":
            for combo in product(*(self.grid[n] for n in names)):
                yield dict(zip(names, combo))
            return
        for i in range(self.samples):
            sample = {
                n: d.sample(np.random.default_rng([self.seed, i, zlib.crc32(n.encode())]))
                for n, d in self.random.items()
            }
            for combo in product(*(self.grid[n] for n in names)):
                yield {**dict(zip(names, combo)), **sample}


def load_sweep(path: str | Path) -> SweepConfig:
    """Read and validate a sweep TOML file."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise ParameterError("reading a sweep TOML needs Python >= 3.11 or pip install tomli") from None

    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ParameterError(f"cannot read sweep file {p}: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ParameterError(f"{p} is not valid TOML: {exc}") from None
    return parse_sweep(doc, source=str(p))


def _table(doc: Mapping[str, Any], key: str, source: str) -> dict[str, Any]:
    t = doc.get(key, {})
    if not isinstance(t, dict):
        raise ParameterError(f"{source}: [{key}] must be a table")
    return t


def _valid_names(pairs: Iterable[tuple[str | None, str]]) -> str:
    gains = sorted(set().union(*(controller_gain_types(h, lo)[0] for h, lo in pairs)))
    return f"run: {', '.join(RUN_PARAMS)}; plant: {', '.join(plant_names())}; controller: {', '.join(gains)}"


def parse_sweep(doc: Mapping[str, Any], *, source: str = "<sweep>") -> SweepConfig:
    """Validate a parsed TOML document; every error is one line naming the offending entry."""
    unknown = sorted(set(doc) - set(_SECTIONS))
    if unknown:
        raise ParameterError(f"{source}: unknown section(s) {unknown}; valid: {', '.join(_SECTIONS)}")
    sw, grid_t, rand_t, fixed_t = (_table(doc, k, source) for k in _SECTIONS)
    bad = sorted(set(sw) - set(_SWEEP_KEYS))
    if bad:
        raise ParameterError(f"{source}: unknown key(s) {bad} in [sweep]; valid: {', '.join(_SWEEP_KEYS)}")
    if "experiment" not in sw:
        raise ParameterError(f"{source}: [sweep] needs experiment = one of {', '.join(EXPERIMENTS)}")
    experiment = sw["experiment"]
    duration = sw.get("duration_s")
    if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))):
        raise ParameterError(f"{source}: [sweep] duration_s must be a number of seconds, got {duration!r}")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise ParameterError(f"{source}: [sweep] duration_s = {duration!r} must be a finite number of seconds > 0")
    try:
        base = configure(experiment, duration_s=duration)  # checks the experiment's name
    except ParameterError as exc:
        raise ParameterError(f"{source}: [sweep] {exc}") from None
    mode = sw.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise ParameterError(f"{source}: [sweep] mode = {mode!r}; valid: grid, random")
    nominal = sw.get("nominal", "baseline")
    if nominal not in _NOMINAL:
        raise ParameterError(f"{source}: [sweep] nominal = {nominal!r}; valid: {', '.join(_NOMINAL)}")
    human_model = sw.get("human_model", "motion")
    if human_model not in HUMAN_MODELS:
        raise ParameterError(f"{source}: [sweep] human_model = {human_model!r}; valid: {', '.join(HUMAN_MODELS)}")
    save_runs = sw.get("save_runs", False)
    if not isinstance(save_runs, bool):
        raise ParameterError(f"{source}: [sweep] save_runs must be true or false, got {save_runs!r}")
    if mode == "grid":
        extra = [k for k in ("samples", "seed") if k in sw] + (["[random]"] if rand_t else [])
        if extra:
            raise ParameterError(
                f'{source}: {", ".join(extra)} given but mode = "grid"; set mode = "random" '
                "(samples of [random], each combined with every [grid] point) or remove them"
            )
        samples, seed = 0, 0
    else:
        samples, seed = sw.get("samples"), sw.get("seed", 0)
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ParameterError(
                f'{source}: mode = "random" needs [sweep] samples = a whole number >= 1, got {samples!r}'
            )
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ParameterError(f"{source}: [sweep] seed must be a whole number >= 0, got {seed!r}")
        if not rand_t:
            raise ParameterError(f'{source}: mode = "random" needs a [random] table of distributions')

    # Each name in one section only.
    seen: dict[str, str] = {}
    for sec, t in (("fixed", fixed_t), ("grid", grid_t), ("random", rand_t)):
        for name in t:
            if name in seen:
                raise ParameterError(f"{source}: {name} appears in both [{seen[name]}] and [{sec}]; give it once")
            seen[name] = sec

    for n, vals in grid_t.items():
        if not isinstance(vals, list) or not vals:
            raise ParameterError(f"{source}: [grid] {n} must be a non-empty list of values, got {vals!r}")

    # Controller choices first: the valid gain names depend on them.
    def choices(name: str, default: str | None) -> list:
        where = f"{source}: [{seen.get(name, 'sweep')}]"
        if name in fixed_t:
            vals = [fixed_t[name]]
        elif name in grid_t:
            vals = grid_t[name]
        elif name in rand_t:
            spec = rand_t[name]
            if not (
                isinstance(spec, dict)
                and set(spec) == {"choice"}
                and isinstance(spec["choice"], list)
                and spec["choice"]
            ):
                raise ParameterError(f"{where} {name} is a name: use {{ choice = [...] }}, got {spec!r}")
            vals = spec["choice"]
        else:
            return [default]
        return [coerce(name, "str", v, where) for v in vals]

    if experiment == "set1":
        for name, why in SET1_ABSENT.items():
            if name in seen:
                raise ParameterError(f"{source}: [{seen[name]}] {name}: {why}")
    pairs = list(dict.fromkeys(product(choices("high", base.high), choices("low", base.low))))
    per_pair = {pair: controller_gain_types(*pair) for pair in pairs}
    gain_types: dict[str, str] = {}
    for types, _ in per_pair.values():
        gain_types.update(types)
    for name, sec in seen.items():
        if name in RUN_PARAMS or is_plant_name(name):
            continue
        for (h, lo), (_types, fixed_names) in per_pair.items():
            if name in fixed_names:
                raise ParameterError(
                    f"{source}: [{sec}] {name} is fixed by the controller name {controller_label(h, lo)}; "
                    "choose another controller"
                )
        if name not in gain_types:
            raise ParameterError(f"{source}: unknown parameter {name!r} in [{sec}]; valid: {_valid_names(pairs)}")
        for (h, lo), (types, _) in per_pair.items():  # a gain must apply to every controller of the sweep
            if name not in types:
                raise ParameterError(
                    f"{source}: [{sec}] {name} is not a gain of {controller_label(h, lo)} "
                    f"(its gains: {', '.join(sorted(types))})"
                )
    if "valve_gain_scale" in seen and {"hyd_flow_gain_1", "hyd_flow_gain_2"} & set(seen):
        raise ParameterError(
            f"{source}: give valve_gain_scale or hyd_flow_gain_1/2, not both (the scale multiplies both)"
        )

    fixed = {n: coerce(n, param_type(n, gain_types), v, f"{source}: [fixed]") for n, v in fixed_t.items()}
    grid = {
        n: tuple(coerce(n, param_type(n, gain_types), v, f"{source}: [grid]") for v in vals)
        for n, vals in grid_t.items()
    }
    random = {n: _dist(n, param_type(n, gain_types), spec, f"{source}: [random]") for n, spec in rand_t.items()}
    return SweepConfig(
        experiment=experiment,
        duration_s=base.duration_s,
        mode=mode,
        samples=samples,
        seed=seed,
        nominal=nominal,
        save_runs=save_runs,
        human_model=human_model,
        fixed=fixed,
        grid=grid,
        random=random,
        source=source,
    )


def _dist(name: str, kind: str, spec: Any, where: str) -> Dist:
    if not isinstance(spec, dict):
        raise ParameterError(
            f'{where} {name} must be {{ dist = "uniform", low = …, high = … }} or {{ choice = [...] }}'
        )
    if "choice" in spec:
        if set(spec) != {"choice"} or not isinstance(spec["choice"], list) or not spec["choice"]:
            raise ParameterError(f"{where} {name}: {{ choice = [...] }} takes one non-empty list and nothing else")
        return Dist("choice", choices=tuple(coerce(name, kind, v, where) for v in spec["choice"]))
    dists = ("uniform", "loguniform", "integers")
    if set(spec) != {"dist", "low", "high"} or spec["dist"] not in dists:
        raise ParameterError(
            f"{where} {name} = {spec!r}: need dist (one of {', '.join(dists)}), low and high, or choice = [...]"
        )
    kind_needed = "int" if spec["dist"] == "integers" else "float"
    if kind not in ("float", "int") or (kind == "int" and kind_needed != "int"):
        raise ParameterError(
            f"{where} {name} takes {'integers or choice' if kind == 'int' else 'choice = [...]'}, "
            f"not dist = {spec['dist']!r}"
        )
    lo, hi = (coerce(name, kind_needed, spec[k], where) for k in ("low", "high"))
    if not lo < hi:
        raise ParameterError(f"{where} {name}: low = {lo!r} must be below high = {hi!r}")
    if spec["dist"] == "loguniform" and lo <= 0:
        raise ParameterError(f"{where} {name}: loguniform needs low > 0, got {lo!r}")
    return Dist(spec["dist"], float(lo), float(hi))
