# Helpers shared by all rules: config validation, the grid, canonical wildcard values
# and the path patterns of every output. No model logic here: rules call the ecmfate package.
import itertools
import os
import re
import shlex
import sys
from pathlib import Path

from snakemake.utils import validate

import ecmfate
from ecmfate.config import ConfigError, check_config, fmt, locate
from ecmfate.params import Params


def _config_files():
    """Config files in precedence order (later wins): the Snakefile's `configfile:`, then the
    --configfile files in command-line order; shown relative to the working directory."""
    cli = [Path(f) for f in workflow.overwrite_configfiles or []]
    ordered = [Path(f) for f in workflow.configfiles if Path(f) not in cli] + cli
    return [Path(f).resolve().relative_to(Path.cwd()) if Path(f).resolve().is_relative_to(Path.cwd()) else f
            for f in ordered]


try:
    check_config(config, Path(workflow.basedir) / "workflow" / "schemas" / "config.schema.yaml")
except ConfigError as _exc:
    # one line naming the key (and the file and line that set it), no traceback; nothing has
    # been scheduled yet. YAML syntax errors and missing --configfile files are caught by
    # Snakemake before this code runs (docs/reliability.md; `ecmfate check-config` names them).
    # exit status 2, as `ecmfate check-config` gives for the same config (ecmfate --help lists the codes)
    print(f"ecmfate: invalid config: {locate(_exc, _config_files())}", file=sys.stderr)
    sys.exit(2)
validate(config, "../schemas/config.schema.yaml")  # also fills the schema's defaults

# --------------------------------------------------------------------------- the grid
TISSUES = config["tissues"]
GRID = config["grid"]
SEEDS = [str(s) for s in config["seeds"]]
REGION = config.get("region", "wound")
FIGURES = config.get("figures", {})
MODEL_VERSION = ecmfate.MODEL_VERSION

# model overrides split by the first stage that reads them, so that an override reruns only
# the stages that depend on it (Params.stage_of)
_OVR = {k: v for k, v in config.get("model", {}).items()}
_STAGE = {k: Params.stage_of(k) for k in _OVR}


def _sets(*stages):
    items = [(k, v) for k, v in sorted(_OVR.items()) if _STAGE[k] in stages]
    out = []
    for k, v in items:
        if isinstance(v, (list, tuple)):
            v = ",".join(fmt(x) for x in v)
        elif not isinstance(v, str):
            v = fmt(v) if not isinstance(v, bool) else str(v).lower()
        out.append(f"--set {shlex.quote(f'{k}={v}')}")
    return " ".join(out)


SETS_HOMEOSTASIS = _sets("homeostasis", "output")
SETS_RECONSTRUCTION = _sets("reconstruction", "output")
SETS_QUANTIFY = _sets("quantify")

RUNS = [
    dict(tissue=t, nu_f=fmt(a), P_f=fmt(b), nu_D=fmt(c), seed=s)
    for t, a, b, c, s in itertools.product(GRID["tissue"], GRID["nu_f"], GRID["P_f"], GRID["nu_D"], SEEDS)
]

# ------------------------------------------------------------------------------ paths
NUMBA_CACHE = ".numba_cache"
WARM = "results/.numba_warm.done"
HOMEOSTASIS = "results/homeostasis/{tissue}/seed~{seed}.h5"
INJURED = "results/injured/{tissue}/seed~{seed}.h5"
POINT = "{tissue}/nuf~{nu_f}_Pf~{P_f}_nuD~{nu_D}/seed~{seed}"
RECONSTRUCTION = f"results/reconstruction/{POINT}.h5"
QUANTIFIERS = f"results/quantifiers/{POINT}.csv"
UPSILON_TABLE = "results/tables/upsilon.csv"


def numba_env(threads="{threads}"):
    """Shell prefix: numba threads from the rule's threads, a project-local JIT cache."""
    return f"NUMBA_NUM_THREADS={threads} NUMBA_CACHE_DIR={NUMBA_CACHE} MPLBACKEND=Agg"


def _python():
    """The interpreter that runs the package in the shell commands, namely the one running Snakemake
    (so no job depends on the caller's PATH: `.venv/bin/snakemake` works without an
    activated virtualenv), or the job's own `python` under --use-conda, where the job runs in
    the environment.yml environment instead."""
    from snakemake.settings.types import DeploymentMethod

    if DeploymentMethod.CONDA in workflow.deployment_settings.deployment_method:
        return "python"
    return shlex.quote(sys.executable)


def ecmfate_cli(threads="{threads}"):
    """Shell prefix `<env> <python> -m ecmfate` of the jobs that call the command line."""
    return f"{numba_env(threads)} {_python()} -m ecmfate"


def point_path(pattern, **point):
    return pattern.format(**{k: (fmt(v) if k != "tissue" else v) for k, v in point.items()})


def video_point(video):
    """The grid point (tissue, nu_f, P_f, nu_D, seed; canonical strings) that a video shows."""
    spec = FIGURES["videos"][video]
    return {k: (fmt(spec[k]) if k in ("nu_f", "P_f", "nu_D") else str(spec[k]))
            for k in ("tissue", "nu_f", "P_f", "nu_D", "seed")}


def video_snapshot_sets(wildcards):
    """Extra --set of a reconstruction that a video shows: a snapshot every video_snapshot_every."""
    point = {k: wildcards[k] for k in ("tissue", "nu_f", "P_f", "nu_D", "seed")}
    if any(video_point(v) == point for v in FIGURES.get("videos", {})):
        every = fmt(FIGURES.get("video_snapshot_every", 1.0))
        return f" --set snapshot_every={every}"
    return ""


def all_reconstructions():
    return [RECONSTRUCTION.format(**r) for r in RUNS]


def all_quantifiers():
    return [QUANTIFIERS.format(**r) for r in RUNS]


def tissue_param(wildcards, name):
    return fmt(TISSUES[wildcards.tissue][name])


def upsilon_runs(tissues, nu_D):
    """Quantifier CSVs of every (tissue in tissues, nu_f, P_f, seed) at this nu_D."""
    return [QUANTIFIERS.format(**r) for r in RUNS if r["tissue"] in tissues and r["nu_D"] == fmt(nu_D)]


def manifest(runs):
    """Run descriptions (grid values and the tissue's chi_l, nu_d) matching RUNS entries."""
    out = []
    for r in runs:
        t = TISSUES[r["tissue"]]
        out.append(dict(r, chi_l=t["chi_l"], nu_d=t["nu_d"], path=QUANTIFIERS.format(**r)))
    return out


def package_file(*parts):
    """A source file of the package (``src/ecmfate/PARTS``) as a rule's input, relative to the working
    directory: a clone that is moved or copied with its results keeps its figures up to date (an
    absolute path would be recorded as another set of input files, and every figure would rerun)."""
    return os.path.relpath(Path(workflow.basedir, "src", "ecmfate", *parts))


def plot_module(name):
    """Source file of a plotting module: a figure rule lists it as input, so editing it reruns
    only the figures drawn by it."""
    return package_file("plotting", f"{name}.py")


# ----------------------------------------------------------------------------- figures
SNAPSHOT_FIGS = sorted(FIGURES.get("snapshots", {}))
UPSILON_FIGS = sorted(FIGURES.get("upsilon", {}))
APPENDIX_FIGS = ["figA1_potential", "figA2_pic", "figA3_psi"]
VIDEOS = sorted(FIGURES.get("videos", {}))
FIG = "results/figures/{name}"


def _alt(names):
    return "|".join(names) if names else "^$"


def figure_targets():
    names = SNAPSHOT_FIGS + UPSILON_FIGS + APPENDIX_FIGS + ["phase_upsilon"]
    if "model" in FIGURES:
        names.append("fig1_model")
    out = [f"results/figures/{n}.{ext}" for n in names for ext in ("pdf", "png")]
    out += ["results/tables/table1_parameters.csv", "results/tables/table1_parameters.md"]
    out += [f"results/videos/{v}.mp4" for v in VIDEOS]
    return out


def snapshot_inputs(wildcards):
    spec = FIGURES["snapshots"][wildcards.snapfig]
    return [point_path(RECONSTRUCTION, tissue=spec["tissue"], nu_f=a, P_f=b, nu_D=spec["nu_D"], seed=spec["seed"])
            for a, b in spec["rows"]]


def upsilon_inputs(wildcards):
    spec = FIGURES["upsilon"][wildcards.upsfig]
    return upsilon_runs(spec["tissues"], spec["nu_D"])


def upsilon_manifest(wildcards):
    spec = FIGURES["upsilon"][wildcards.upsfig]
    return manifest([r for r in RUNS if r["tissue"] in spec["tissues"] and r["nu_D"] == fmt(spec["nu_D"])])
