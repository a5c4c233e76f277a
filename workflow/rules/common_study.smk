# Helpers of the issue-14 instruments, kept apart from the rules (snakemake --lint): the run
# diagnostics figures of Figs. 3-4 (figures.smk) and the calibration study (calibration.smk).
# Included after common.smk, whose names (TISSUES, FIGURES, fmt, Params, ...) they use.


# ------------------------------------------------------- run diagnostics
def _diagnostic_points():
    """{name: grid point} of the runs of Figs. 3-4: `<snapfig>_<row>` (rows I, II, ...)."""
    out = {}
    for fig, spec in FIGURES.get("snapshots", {}).items():
        for i, (a, b) in enumerate(spec["rows"]):
            out[f"{fig}_{'I' * (i + 1) if i < 3 else i + 1}"] = dict(tissue=spec["tissue"], nu_f=a, P_f=b,
                                                                      nu_D=spec["nu_D"], seed=spec["seed"])
    return out


DIAGNOSTIC_FIGS = _diagnostic_points()


def diagnostic_targets():
    return [f"results/figures/diagnostics/{n}.{ext}" for n in sorted(DIAGNOSTIC_FIGS) for ext in ("pdf", "png")]


# ------------------------------------------------------- the calibration study
import yaml

from ecmfate.config import ConfigError, _check_model, check_schema


_CAL_FILE = Path(workflow.basedir) / "config" / "calibration.yaml"


def _load_calibration():
    cal = config.get("calibration")
    if cal is None:
        cal = (yaml.safe_load(_CAL_FILE.read_text()) or {}).get("calibration", {}) if _CAL_FILE.is_file() else None
    if cal is None:
        return None
    try:
        check_schema(cal, Path(workflow.basedir) / "workflow" / "schemas" / "calibration.schema.yaml")
        for name, v in cal["variants"].items():
            for where, sets in (("base", cal.get("base", {}) or {}), (f"variants.{name}.set", v.get("set", {}) or {})):
                try:
                    _check_model({**config.get("model", {}), **(cal.get("base", {}) or {}), **sets})
                except ConfigError as exc:
                    raise ConfigError(f"{where}: {exc}") from None
            for c in v.get("cases", []) or []:
                if c not in cal["cases"]:
                    raise ConfigError(f"variants.{name}.cases: {c!r} is not a case (cases: {', '.join(cal['cases'])})")
        for name, case in cal["cases"].items():
            if case["tissue"] not in TISSUES:
                raise ConfigError(f"cases.{name}.tissue: {case['tissue']!r} is not defined under 'tissues' "
                                  f"(defined: {', '.join(sorted(TISSUES))})")
        for v in cal.get("confirm", []) or []:
            if v not in cal["variants"]:
                raise ConfigError(f"confirm: {v!r} is not a variant")
    except ConfigError as exc:
        print(f"ecmfate: invalid calibration config: calibration.{exc}", file=sys.stderr)
        sys.exit(1)
    return cal


CAL = _load_calibration() or {"seeds": [], "cases": {}, "variants": {}}
CAL_VARIANTS = CAL["variants"]
CAL_CASES = CAL["cases"]
CAL_REGION = CAL.get("region", "wound")

# A homeostasis (and its cut) depends only on a variant's overrides that the homeostasis reads
# (Params.stage_of): variants that agree on those share one, under a directory named by them.
CAL_HOM = "results/calibration/homeostasis/{hkey}/{tissue}/seed~{seed}.h5"
CAL_INJ = "results/calibration/injured/{hkey}/{tissue}/seed~{seed}.h5"
CAL_REC = "results/calibration/{variant}/reconstruction/{case}/seed~{seed}.h5"
CAL_QUANT = "results/calibration/{variant}/quantifiers/{case}/seed~{seed}.csv"
CAL_RUNS = "results/calibration/runs.csv"
CAL_SUMMARY = "results/calibration/summary.csv"


def cal_seeds(variant):
    seeds = [str(s) for s in CAL["seeds"]]
    if CAL.get("screen", True) and variant not in (CAL.get("confirm", []) or []):
        return seeds[:1]
    return seeds


def cal_cases(variant):
    return list(CAL_VARIANTS[variant].get("cases") or CAL_CASES)


def _cal_overrides(variant):
    return {**(config.get("model", {}) or {}), **(CAL.get("base", {}) or {}), **(CAL_VARIANTS[variant].get("set") or {})}


def _hom_overrides(variant):
    """The variant's own overrides (base: and set:) that its homeostasis reads; the main config's model:
    applies to every variant alike, so it does not name the directory (a change of it reruns the jobs
    through their params)."""
    own = {**(CAL.get("base", {}) or {}), **(CAL_VARIANTS[variant].get("set") or {})}
    return {k: v for k, v in sorted(own.items()) if Params.stage_of(k) in ("homeostasis", "output")}


def _fmt_set(v):
    if isinstance(v, (list, tuple)):
        return ",".join(fmt(x) for x in v)
    if isinstance(v, bool):
        return str(v).lower()
    return v if isinstance(v, str) else fmt(v)


def cal_hkey(variant):
    """The directory of a variant's homeostasis: its homeostasis-stage overrides as NAME-VALUE joined
    by '__' ('defaults' when there are none), e.g. cell_population_cap-never__density_smoothing_length-4."""
    o = _hom_overrides(variant)
    return "__".join(f"{k}-{_fmt_set(v)}" for k, v in o.items()) or "defaults"


CAL_HKEYS = {cal_hkey(v): v for v in reversed(list(CAL_VARIANTS))}  # hkey -> a variant that has it


def cal_sets(variant, *stages):
    """--set options of a variant's overrides read by these stages (Params.stage_of)."""
    out = []
    for k, v in sorted(_cal_overrides(variant).items()):
        if Params.stage_of(k) not in stages:
            continue
        out.append(f"--set {shlex.quote(f'{k}={_fmt_set(v)}')}")
    return " ".join(out)


def cal_runs():
    """Run descriptions of the study (the manifest of the summary): one per variant, case and seed."""
    out = []
    for variant in CAL_VARIANTS:
        for case in cal_cases(variant):
            c = CAL_CASES[case]
            t = TISSUES[c["tissue"]]
            for seed in cal_seeds(variant):
                out.append(dict(variant=variant, case=case, tissue=c["tissue"], chi_l=t["chi_l"], nu_d=t["nu_d"],
                                nu_f=c["nu_f"], P_f=c["P_f"], nu_D=c["nu_D"], seed=int(seed),
                                path=CAL_QUANT.format(variant=variant, case=case, seed=seed)))
    return out


def _case(wc):
    return CAL_CASES[wc.case]
