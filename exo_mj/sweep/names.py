"""The names a sweep may set, their TOML types, and the check of one value against its type.

Three kinds of names:

* the run's own (:data:`RUN_PARAMS`): the controller pair and the two seeds;
* plant edits: :data:`PLANT_PARAMS`, the model's ``<numeric>`` names
  (``exo_mj.params.HYD_NUMERIC_FIELDS``) and the valve's data-sheet entries
  (``exo_mj.rig.DATASHEET_NUMERIC_FIELDS``), all floats;
* controller gains: the init fields of the controller's components that
  ``make_controller`` accepts, found by :func:`controller_gain_types`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from ..control import ForceLoop, NominalModel, ReferenceFilter
from ..control.cascade import HIGH_LEVEL, LOW_LEVEL
from ..experiments import check_controller_names
from ..params import HYD_NUMERIC_FIELDS, ParameterError
from ..rig import DATASHEET_NUMERIC_FIELDS

#: Parameters of the run itself (TOML value type).
RUN_PARAMS: dict[str, str] = {"high": "str", "low": "str", "human_seed": "int", "noise_seed": "int"}
#: Plant parameters besides the model's <numeric> names (HYD_NUMERIC_FIELDS), all floats.
PLANT_PARAMS: tuple[str, ...] = ("payload_kg", "interface_stiffness_nm_rad", "valve_gain_scale")


def is_plant_name(name: str) -> bool:
    """True for a plant edit (PLANT_PARAMS, a model <numeric> name or a valve data-sheet entry)."""
    return name in PLANT_PARAMS or name in HYD_NUMERIC_FIELDS or name in DATASHEET_NUMERIC_FIELDS


def plant_names() -> list[str]:
    return list(PLANT_PARAMS) + list(HYD_NUMERIC_FIELDS)


def controller_label(high: str | None, low: str) -> str:
    """``"farc+c3"``, or ``"c3"`` for a tracking controller alone (Set1)."""
    return f"{high}+{low}" if high else low


def controller_gain_types(high: str | None, low: str) -> tuple[dict[str, str], set[str]]:
    """Sweepable gains of ``make_controller(high, low, …)``: ({name: "float"|"bool"|"str"}, fixed names).

    The same names make_controller accepts, minus ``sample_time_s`` (the sensors' sample time)
    and fields that are not TOML values (callables); "fixed" are those the controller name
    sets (e.g. Γ1 of "fdrc"), which an override may not change.
    """
    motion_cls, low_fixed = LOW_LEVEL[low]
    parts: list[tuple[type, Mapping[str, float]]] = [(NominalModel, {}), (motion_cls, low_fixed)]
    if high is not None:
        parts += [(ForceLoop, HIGH_LEVEL[high]), (ReferenceFilter, {})]
    types: dict[str, str] = {}
    fixed: set[str] = set()
    for cls, fx in parts:
        fixed |= set(fx)
        for f in fields(cls):
            t = _type_name(f.type)
            if f.init and f.name != "sample_time_s" and t in ("float", "bool", "str"):
                types[f.name] = t
    return {k: v for k, v in types.items() if k not in fixed}, fixed


def _type_name(annotation: Any) -> str:
    """ "float" for float, "float | None" or their string forms (postponed annotations)."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    return text.replace(" | None", "").replace("Optional[", "").rstrip("]")


def param_type(name: str, gain_types: Mapping[str, str]) -> str | None:
    """The TOML type of ``name`` ("str", "int", "float", "bool"), or None if it is not a parameter."""
    if name in RUN_PARAMS:
        return RUN_PARAMS[name]
    if is_plant_name(name):
        return "float"
    return gain_types.get(name)


def coerce(name: str, kind: str, value: Any, where: str) -> Any:
    """Check one TOML value against its parameter's type; floats are stored as float."""
    if kind == "str":
        if not isinstance(value, str):
            raise ParameterError(f"{where} {name} must be a string, got {value!r}")
        try:
            check_controller_names(value if name == "high" else None, value if name == "low" else None)
        except ParameterError as exc:
            raise ParameterError(f"{where} {exc}") from None
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ParameterError(f"{where} {name} must be true or false, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{where} {name} must be a number, got {value!r}")
    if kind == "int":
        if int(value) != value or value < 0:
            raise ParameterError(f"{where} {name} must be a whole number >= 0, got {value!r}")
        return int(value)
    if not math.isfinite(value):
        raise ParameterError(f"{where} {name} must be finite, got {value!r}")
    return float(value)
