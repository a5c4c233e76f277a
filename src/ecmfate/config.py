"""Checks of the workflow configuration (config/config.yaml and extra --configfile files).

Used by ``workflow/rules/common.smk`` before any job is scheduled: the JSON schema
(``workflow/schemas/config.schema.yaml``) first, then the cross-field rules a schema cannot
express (grid tissues defined, no duplicate values, figure points inside the grid, model
overrides that are real parameters). Every problem is reported as one line naming the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from .params import ParameterError, Params

__all__ = ["ConfigError", "check_config", "fmt"]


class ConfigError(ValueError):
    """A configuration problem; the message names the offending key."""


def fmt(v) -> str:
    """Canonical, round-trippable, file-name-safe text of one grid value (0.25, 2, 0.001)."""
    if isinstance(v, bool):
        raise ConfigError(f"boolean {v!r} where a number is expected")
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    return f"{v:.12g}" if isinstance(v, float) else str(v)


def _key(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def _describe(err) -> str:
    """One line for a jsonschema error: the key, the value, what was expected."""
    key = _key(err.absolute_path)
    v = err.validator
    inst = err.instance
    if v == "additionalProperties":
        extra = sorted(set(inst) - set(err.schema.get("properties", {}))) if isinstance(inst, dict) else []
        allowed = sorted(err.schema.get("properties", {}))
        names = ", ".join(repr(e) for e in extra)
        where = f" in {key}" if err.absolute_path else ""
        return f"unknown key {names}{where} (allowed: {', '.join(allowed)})"
    if v == "required":
        return f"{key}: {err.message}"
    if v == "type":
        hint = ""
        if isinstance(inst, str) and err.validator_value in ("number", "integer"):
            hint = " (a number written as text? YAML reads 1e-3 as a string: write 1.0e-3)"
        return f"{key}: {inst!r} is not of type {err.validator_value}{hint}"
    if v in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        return f"{key}: {inst!r} is out of range ({err.message.split(' is ', 1)[-1]})"
    if v == "minItems":
        return f"{key}: the list must not be empty" if err.validator_value == 1 else f"{key}: {err.message}"
    if v == "uniqueItems":
        return f"{key}: duplicate values in {inst!r}"
    if v == "minProperties":
        return f"{key}: must not be empty"
    return f"{key}: {err.message}"


def check_schema(config: Mapping[str, Any], schema_path: str | Path) -> None:
    import jsonschema
    import yaml

    schema = yaml.safe_load(Path(schema_path).read_text())
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: (list(map(str, e.absolute_path)), e.validator))
    if errors:
        raise ConfigError(_describe(errors[0]))


def check_config(config: Mapping[str, Any], schema_path: str | Path) -> None:
    """Raise :class:`ConfigError` (one line, naming the key) for the first problem found."""
    check_schema(config, schema_path)
    tissues = config["tissues"]
    grid = config["grid"]
    for i, t in enumerate(grid["tissue"]):
        if t not in tissues:
            raise ConfigError(f"grid.tissue[{i}]: {t!r} is not defined under 'tissues' "
                              f"(defined: {', '.join(sorted(tissues))})")
    for key in ("nu_f", "P_f", "nu_D"):
        texts = [fmt(v) for v in grid[key]]
        if len(set(texts)) != len(texts):
            raise ConfigError(f"grid.{key}: duplicate values in {list(grid[key])}")
    model = config.get("model", {}) or {}
    for name in ("chi_l", "nu_d", "nu_f", "P_f", "nu_D"):
        if name in model:
            raise ConfigError(f"model.{name}: set by 'tissues' or 'grid', not under 'model'")
    try:
        Params.from_dict(model)
    except ParameterError as exc:
        raise ConfigError(f"model: {exc}") from None
    for name, t in tissues.items():
        try:
            Params.from_dict(model, chi_l=t["chi_l"], nu_d=t["nu_d"])
        except ParameterError as exc:
            raise ConfigError(f"tissues.{name}: {exc}") from None

    seeds = {fmt(s) for s in config["seeds"]}
    figs = config.get("figures", {}) or {}

    def in_grid(where, tissue, nu_f=None, P_f=None, nu_D=None, seed=None):
        checks = [("tissue", tissue, grid["tissue"]), ("nu_f", nu_f, grid["nu_f"]), ("P_f", P_f, grid["P_f"]),
                  ("nu_D", nu_D, grid["nu_D"])]
        for key, val, allowed in checks:
            if val is not None and fmt(val) not in {fmt(a) for a in allowed}:
                raise ConfigError(f"figures.{where}.{key}: {val!r} is not in grid.{key} {list(allowed)}")
        if seed is not None and fmt(seed) not in seeds:
            raise ConfigError(f"figures.{where}.seed: {seed!r} is not in seeds {list(config['seeds'])}")

    for name, spec in (figs.get("snapshots") or {}).items():
        for nu_f, P_f in spec["rows"]:
            in_grid(f"snapshots.{name}", spec["tissue"], nu_f, P_f, spec["nu_D"], spec["seed"])
    for name, spec in (figs.get("upsilon") or {}).items():
        for t in spec["tissues"]:
            in_grid(f"upsilon.{name}", t, nu_D=spec["nu_D"])
    if "model" in figs:
        in_grid("model", **figs["model"])
    for name, spec in (figs.get("videos") or {}).items():
        in_grid(f"videos.{name}", **spec)
