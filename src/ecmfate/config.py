"""Checks of the workflow configuration (config/config.yaml and extra --configfile files).

Used by ``workflow/rules/common.smk`` before any job is scheduled: the JSON schema
(``workflow/schemas/config.schema.yaml``) first, then the cross-field rules a schema cannot
express (grid tissues defined, no duplicate values, finite numbers, figure points inside the
grid, model overrides that are real parameters with valid values). Every problem is reported
as one line naming the key; :func:`locate` adds the file and line that set it.

Snakemake itself reads the ``--configfile`` files before the workflow's code runs: a YAML
syntax error or a missing file there is reported by Snakemake (without the file name, or with
a traceback for a missing file). ``ecmfate check-config FILE...`` (:func:`load_config_files`)
reads the same files itself and names file, line and column (docs/reliability.md).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

from .params import ParameterError, Params

__all__ = ["ConfigError", "check_config", "fmt", "load_config_files", "locate", "find_schema"]


class ConfigError(ValueError):
    """A configuration problem; the message names the offending key, ``path`` is that key as a
    tuple of mapping keys and list indices (``("grid", "P_f", 0)``), empty when unknown."""

    def __init__(self, message: str, path: Sequence = ()):
        super().__init__(message)
        self.path = tuple(path)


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


def _error_path(err) -> tuple:
    path = tuple(err.absolute_path)
    if err.validator == "additionalProperties" and isinstance(err.instance, dict):
        extra = sorted(set(err.instance) - set(err.schema.get("properties", {})))
        if extra:
            path += (extra[0],)
    return path


def check_schema(config: Mapping[str, Any], schema_path: str | Path) -> None:
    import jsonschema
    import yaml

    schema = yaml.safe_load(Path(schema_path).read_text())
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(config), key=lambda e: (list(map(str, e.absolute_path)), e.validator))
    if errors:
        raise ConfigError(_describe(errors[0]), _error_path(errors[0]))


_SET_ELSEWHERE = ("chi_l", "nu_d", "nu_f", "P_f", "nu_D")


def _check_model(model: Mapping[str, Any]) -> Params:
    """``model:`` overrides: real parameter names, values of the right type (numbers as YAML
    numbers, not text), then the value and cross-field rules of :class:`Params`."""
    import dataclasses
    import difflib

    if not isinstance(model, Mapping):
        raise ConfigError(f"model: {model!r} is not a mapping of parameter names to values", ("model",))
    fields = {f.name: f for f in dataclasses.fields(Params)}
    for name, value in model.items():
        key = ("model", name)
        if name not in fields:
            close = difflib.get_close_matches(str(name), fields, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"model.{name}: unknown model parameter{hint}; the names are the fields of "
                              "ecmfate.params.Params (docs/model.md)", key)
        if name in _SET_ELSEWHERE:
            raise ConfigError(f"model.{name}: set by 'tissues' or 'grid', not under 'model'", key)
        default = fields[name].default
        numeric = isinstance(default, (int, float)) and not isinstance(default, bool)
        items = value if isinstance(default, tuple) and isinstance(value, (list, tuple)) else [value]
        if (numeric or isinstance(default, tuple)) and any(isinstance(v, str) for v in items):
            raise ConfigError(f"model.{name}: {value!r} is text, not a number (YAML reads 1e-3 as a string: "
                              "write 1.0e-3)", key)
        if isinstance(default, tuple) and not isinstance(value, (list, tuple)):
            raise ConfigError(f"model.{name}: {value!r} is not a list of numbers", key)
    try:
        return Params.from_dict(model)
    except ParameterError as exc:
        msg = str(exc)
        m = re.match(r"parameter '(\w+)':? ?(.*)", msg)
        if m and m.group(1) in model:
            raise ConfigError(f"model.{m.group(1)}: {m.group(2)}", ("model", m.group(1))) from None
        raise ConfigError(f"model: {msg}", ("model",)) from None


def _finite(where: str, path: tuple, values) -> None:
    for i, v in enumerate(values):
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{where}[{i}]: {v!r} is not a finite number", path + (i,))


def check_config(config: Mapping[str, Any], schema_path: str | Path) -> None:
    """Raise :class:`ConfigError` (one line, naming the key) for the first problem found."""
    check_schema(config, schema_path)
    tissues = config["tissues"]
    grid = config["grid"]
    for i, t in enumerate(grid["tissue"]):
        if t not in tissues:
            raise ConfigError(f"grid.tissue[{i}]: {t!r} is not defined under 'tissues' "
                              f"(defined: {', '.join(sorted(tissues))})", ("grid", "tissue", i))
    for key in ("nu_f", "P_f", "nu_D"):
        _finite(f"grid.{key}", ("grid", key), grid[key])
        texts = [fmt(v) for v in grid[key]]
        if len(set(texts)) != len(texts):
            raise ConfigError(f"grid.{key}: duplicate values in {list(grid[key])}", ("grid", key))
    model = config.get("model", {}) or {}
    params = _check_model(model)
    for duration in ("t_homeostasis", "t_reconstruction"):
        if getattr(params, duration) > 0 and int(round(getattr(params, duration) / params.dt)) < 1:
            name = "dt" if "dt" in model else duration
            raise ConfigError(f"model.{name}: dt = {params.dt:g} is longer than {duration} = "
                              f"{getattr(params, duration):g}: no time step would run", ("model", name))
    for name, t in tissues.items():
        try:
            Params.from_dict(model, chi_l=t["chi_l"], nu_d=t["nu_d"])
        except ParameterError as exc:
            raise ConfigError(f"tissues.{name}: {exc}", ("tissues", name)) from None

    seeds = {fmt(s) for s in config["seeds"]}
    figs = config.get("figures", {}) or {}

    def in_grid(where, tissue, nu_f=None, P_f=None, nu_D=None, seed=None):
        checks = [("tissue", tissue, grid["tissue"]), ("nu_f", nu_f, grid["nu_f"]), ("P_f", P_f, grid["P_f"]),
                  ("nu_D", nu_D, grid["nu_D"])]
        for key, val, allowed in checks:
            if val is not None and fmt(val) not in {fmt(a) for a in allowed}:
                raise ConfigError(f"figures.{where}.{key}: {val!r} is not in grid.{key} {list(allowed)}",
                                  ("figures", *where.split("."), key))
        if seed is not None and fmt(seed) not in seeds:
            raise ConfigError(f"figures.{where}.seed: {seed!r} is not in seeds {list(config['seeds'])}",
                              ("figures", *where.split("."), "seed"))

    for name, spec in (figs.get("snapshots") or {}).items():
        for i, (nu_f, P_f) in enumerate(spec["rows"]):
            try:
                in_grid(f"snapshots.{name}", spec["tissue"], nu_f, P_f, spec["nu_D"], spec["seed"])
            except ConfigError as exc:
                if exc.path[-1] in ("nu_f", "P_f"):  # point at the row that holds the value
                    raise ConfigError(f"figures.snapshots.{name}.rows[{i}]: {str(exc).split(': ', 1)[1]}",
                                      ("figures", "snapshots", name, "rows", i)) from None
                raise
    for name, spec in (figs.get("upsilon") or {}).items():
        for i, t in enumerate(spec["tissues"]):
            try:
                in_grid(f"upsilon.{name}", t, nu_D=spec["nu_D"])
            except ConfigError as exc:
                if exc.path[-1] == "tissue":
                    raise ConfigError(f"figures.upsilon.{name}.tissues[{i}]: {str(exc).split(': ', 1)[1]}",
                                      ("figures", "upsilon", name, "tissues", i)) from None
                raise
    if "model" in figs:
        in_grid("model", **figs["model"])
    for name, spec in (figs.get("videos") or {}).items():
        in_grid(f"videos.{name}", **spec)


# ------------------------------------------------------------------ files and lines
def _merge(base: dict, extra: Mapping) -> dict:
    """Snakemake's merge of config files: mappings merge key by key, anything else (lists
    included) is replaced whole by the later file."""
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = dict(v) if isinstance(v, Mapping) else v
    return base


def load_config_files(files: Sequence[str | Path]) -> dict:
    """Read and merge config files in ``--configfile`` order. A missing file, a YAML syntax
    error (with file, line and column) or a top level that is not a mapping raises
    :class:`ConfigError`."""
    import yaml

    merged: dict = {}
    for f in files:
        f = Path(f)
        try:
            text = f.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{f}: no such config file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{f}: cannot read the config file: {exc}") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
            problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            context, cmark = getattr(exc, "context", None), getattr(exc, "context_mark", None)
            if context and cmark is not None:
                problem += f" ({context} at line {cmark.line + 1})"
            raise ConfigError(f"{f}{where}: YAML syntax error: {problem}") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{f}: the top level must be a mapping of keys (got a {type(data).__name__})")
        _merge(merged, data)
    return merged


def _node_at(node, path) -> tuple[Any, int]:
    """The deepest YAML node along ``path`` (for a mapping key: the key's node) and how many
    path entries were matched."""
    import yaml

    depth = 0
    for p in path:
        if isinstance(node, yaml.MappingNode):
            for knode, vnode in node.value:
                if knode.value == str(p):
                    if depth == len(path) - 1:
                        return knode, depth + 1
                    node = vnode
                    break
            else:
                return node, depth
        elif isinstance(node, yaml.SequenceNode) and isinstance(p, int) and 0 <= p < len(node.value):
            node = node.value[p]
        else:
            return node, depth
        depth += 1
    return node, depth


def locate(exc: ConfigError, files: Sequence[str | Path]) -> str:
    """``exc``'s message with the file and line that set its key: the last file (later files
    win) holding the longest part of ``exc.path``. Unchanged when no file holds the key."""
    import yaml

    if not exc.path:
        return str(exc)
    best = None
    for f in reversed([Path(f) for f in files]):
        try:
            root = yaml.compose(f.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            continue
        if root is None:
            continue
        node, depth = _node_at(root, exc.path)
        if depth and (best is None or depth > best[0]):
            best = (depth, f, node.start_mark.line + 1)
        if depth == len(exc.path):
            break
    if best is None:
        return str(exc)
    return f"{exc} [{best[1]}, line {best[2]}]"


def find_schema(explicit: str | Path | None = None) -> Path:
    """The workflow's config schema: ``explicit``, else workflow/schemas/config.schema.yaml of the
    current folder, else of the checkout this package was installed from."""
    candidates = [Path(explicit)] if explicit else [
        Path("workflow/schemas/config.schema.yaml"),
        Path(__file__).resolve().parents[2] / "workflow" / "schemas" / "config.schema.yaml",
    ]
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"config schema not found (tried {', '.join(map(str, candidates))}); give --schema")
