"""Command-line interface: ``ecmfate <command> ...``.

Every command takes ``--set NAME=VALUE`` (repeatable) to override a parameter. Errors are
reported as one line on stderr with a non-zero exit status (:data:`EXIT_CODES`, listed in
``ecmfate --help``; docs/reliability.md):

* 2: bad input (usage, parameters, files, output folder, config), checked before any simulation work;
* 3: a numerical failure (constraints not met, NaN/inf energy), naming the simulated time;
* 130: interrupted.

No output file is written unless the command succeeded (files appear atomically).

Option names are the paper's symbols in lower case (``--chi-l``, ``--nu-d``, ``--nu-f``, ``--p-f``); the
signal death frequency nu_D*, which differed from the unlinking frequency nu_d only by case, is
``--nu-death``. The spellings of earlier versions (``--P-f``, ``--nu-D``) still work but are not listed
(:data:`OLD_SPELLINGS`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "EXIT_CODES", "OLD_SPELLINGS", "INTERNAL_COMMANDS"]

EXIT_OK, EXIT_BAD_INPUT, EXIT_NUMERICAL, EXIT_INTERRUPTED = 0, 2, 3, 130
#: every exit status of ``ecmfate``, with its meaning (the top-level help lists them)
EXIT_CODES = {
    EXIT_OK: "success",
    1: "an unexpected error, i.e. a bug (Python prints a traceback; please report it)",
    EXIT_BAD_INPUT: "bad input: usage, parameters, input files, output path or config (check-config); "
                    "found before any simulation work",
    EXIT_NUMERICAL: "a numerical failure (constraints not met, NaN/inf energy), naming the simulated time",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
}
#: the option spellings of earlier versions, kept as hidden aliases: old -> new
OLD_SPELLINGS = {"--P-f": "--p-f", "--nu-D": "--nu-death"}
#: commands for the workflow and the maintainers, not listed among the user commands
INTERNAL_COMMANDS = {
    "warmup": "compile and cache every numba kernel (the workflow runs it once before its parallel jobs)",
    "record-run": "after a finished run, keep its claims table in docs/last-run/ and rewrite the README's "
                  "\"Does it reproduce the paper?\" section from it (`make record-run`; run from the repository root)",
}


class CLIError(Exception):
    """An error reported to the user as one line."""


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the line breaks of descriptions and epilogs, and ends the help of every option that
    has a default value with "(default: VALUE)". Options whose default is None or a flag's False
    state their default in words in their own help (the tests check that every one does)."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if ("default" in text or d is None or d is argparse.SUPPRESS or isinstance(d, bool)
                or (isinstance(d, list) and not d) or not action.option_strings):
            return text
        return text + " (default: %(default)s)"


def _param_default(name: str):
    """The default of a ``Params`` field (Table 1 or the project's documented choice)."""
    from dataclasses import fields

    from .params import Params

    return next(f.default for f in fields(Params) if f.name == name)


def _add_value(p: argparse.ArgumentParser, new: str, dest: str, help: str, metavar: str) -> None:
    """A float option under its name, and its spelling of earlier versions (if it had another) as a
    hidden alias."""
    p.add_argument(new, type=float, dest=dest, metavar=metavar, help=help)
    for old in (o for o, n in OLD_SPELLINGS.items() if n == new):
        p.add_argument(old, type=float, dest=dest, help=argparse.SUPPRESS)


def _overrides(pairs: list[str] | None) -> dict[str, str]:
    out = {}
    for item in pairs or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise CLIError(f"--set expects NAME=VALUE, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def _params(base=None, sets=None, **named):
    from .params import Params

    values = base.to_dict() if base is not None else {}
    values.update({k: v for k, v in named.items() if v is not None})
    values.update(_overrides(sets))
    return Params.from_dict(values)


def _add_common(p: argparse.ArgumentParser, output=True, seed=False, quiet=False):
    p.add_argument("--set", action="append", metavar="NAME=VALUE", default=[],
                   help="override a model parameter (repeatable), e.g. --set dt=0.02; any field of "
                        "ecmfate.params.Params (docs/model.md)")
    if output:
        p.add_argument("-o", "--output", required=True, type=Path, help="output HDF5 file (required)")
    if seed:
        p.add_argument("--seed", type=int, required=True, help="root random seed, a non-negative integer (required)")
    if quiet:
        p.add_argument("-q", "--quiet", action="store_true",
                       help="print no progress or summary lines (errors are still reported on stderr)")


def _check_steps(params, duration_name: str) -> None:
    """Refuse a phase that would run no time step (``dt`` longer than the phase)."""
    duration = getattr(params, duration_name)
    if duration > 0 and int(round(duration / params.dt)) < 1:
        raise CLIError(f"dt = {params.dt:g} is longer than {duration_name} = {duration:g}: no time step would run")


def _numerical(label: str, t: float, exc: Exception):
    """A RelaxError outside the protocols' time loop, as a SimulationError naming the time."""
    from .protocols import SimulationError

    return SimulationError(f"{label} failed at t = {t:.4f} t_ref: {exc}")


def _cmd_init(args):
    from . import io, protocols

    params = _params(sets=args.set)
    io.check_writable(args.output)
    tissue = protocols.initial_network(params, args.seed)
    io.write_run(args.output, params, [tissue], protocols.timeseries_of([tissue], params, relax_infos=None),
                 io.provenance(seed=args.seed))


def _cmd_relax(args):
    from . import io, mechanics, protocols

    tissue, file_params = io.read_snapshot(args.input, -1)
    params = _params(file_params, args.set)
    io.check_writable(args.output)
    try:
        relaxed, info = mechanics.relax(tissue, params)
    except mechanics.RelaxError as exc:
        raise _numerical("relax", tissue.t, exc) from None
    io.write_run(args.output, params, [relaxed], protocols.timeseries_of([relaxed], params, relax_infos=[info]),
                 io.provenance(seed=None, source=str(args.input)))
    if args.quiet:
        return
    print(f"relaxed (L-BFGS, stops at KKT residual <= {params.solver_residual_rtol:g}): {info.iterations} iterations, "
          f"{'converged' if info.converged else 'iteration cap reached'}; energy {info.energy_start:.6g} -> "
          f"{info.energy:.6g}; relative KKT residual {info.residual:.3g}; max overlap {info.max_overlap:.2g}, "
          f"max link error {info.max_link_error:.2g}")


def _cmd_info(args):
    from . import io

    run = io.read_run(args.input)
    p = run.params
    print(f"{args.input}: {io.FORMAT}, written by ecmfate {run.version}")
    prov = run.provenance
    print(f"  seed {prov.get('seed')}, git {prov.get('git_commit')}, created {prov.get('created')}")
    print(f"  domain {p.domain_area:g} (side {p.box_length:.4g}), chi_l {p.chi_l:g}, nu_d {p.nu_d:g}, "
          f"nu_f {p.nu_f:g}, P_f {p.P_f:g}, nu_D {p.nu_D:g}, dt {p.dt:g}")
    print(f"  {len(run.snapshots)} snapshot(s):")
    for i, s in enumerate(run.snapshots):
        print(f"    {i:5d}  t={s.t:9.3f}  {s.phase:<14s} cells {s.n_cells:5d}  fibres {s.n_fibers:5d} "
              f"(new {int(s.is_new.sum())})  links {s.n_links:5d}  signals {s.n_signals:5d}")
    if run.timeseries:
        n = len(next(iter(run.timeseries.values())))
        print(f"  time series: {n} row(s) of {', '.join(run.timeseries)}")


def _cmd_homeostasis(args):
    from . import io, protocols
    from .mechanics import RelaxError

    params = _params(sets=args.set, chi_l=args.chi_l, nu_d=args.nu_d)
    _check_steps(params, "t_homeostasis")
    io.check_writable(args.output)
    try:
        run = protocols.homeostasis(params, args.seed, progress=not args.quiet)
    except RelaxError as exc:  # the relaxation of the initial network, before the time loop
        raise _numerical("homeostasis (relaxation of the initial network)", 0.0, exc) from None
    io.write_run(args.output, params, run.snapshots, run.timeseries, io.provenance(seed=args.seed))


def _cmd_injure(args):
    from . import io, protocols

    tissue, file_params = io.read_snapshot(args.input, -1)
    params = _params(file_params, args.set)
    io.check_writable(args.output)
    snaps = protocols.injure(tissue, params)
    io.write_run(args.output, params, snaps, protocols.timeseries_of(snaps, params, relax_infos=None),
                 io.provenance(seed=None, source=str(args.input)))


def _cmd_reconstruct(args):
    from . import io, protocols

    tissue, file_params = io.read_snapshot(args.input, -1)
    pre, _ = io.read_snapshot(args.input, 0)
    params = _params(file_params, args.set, nu_f=args.nu_f, P_f=args.P_f, nu_D=args.nu_D)
    _check_steps(params, "t_reconstruction")
    io.check_writable(args.output)
    if args.quantify is not None:
        io.check_writable(args.quantify)
    run = protocols.reconstruct(pre, tissue, params, args.seed, progress=not args.quiet)
    io.write_run(args.output, params, run.snapshots, run.timeseries,
                 io.provenance(seed=args.seed, source=str(args.input)))
    if args.quantify is not None:
        _write_quantifiers(run.snapshots, params, args.quantify)


def _write_quantifiers(snapshots, params, path):
    """The quantifier CSV of ``snapshots`` (what ``ecmfate quantify`` writes), atomically."""
    from . import io, quantifiers

    table = quantifiers.quantify_snapshots(snapshots, params)
    io.write_bytes_atomic(path, table.to_csv(index=False, na_rep="").encode())


def _cmd_quantify(args):
    from . import io

    run = io.read_run(args.input)
    if not run.snapshots:
        raise CLIError(f"{args.input}: the file holds no snapshots")
    params = _params(run.params, args.set)
    io.check_writable(args.output)
    _write_quantifiers(run.snapshots, params, args.output)


def _cmd_diagnose(args):
    """The diagnostic figure of one run (wound and intact bands over time, nu_a(X) maps)."""
    from . import io
    from .plotting.diagnostics import diagnostic_figure
    from .plotting.style import save

    run = io.read_run(args.input)
    params = _params(run.params, args.set)
    suffix = args.output.suffix.lstrip(".").lower()
    if suffix not in ("png", "pdf", "svg"):
        raise CLIError(f"--output must end in .png, .pdf or .svg, got {args.output.name!r}")
    io.check_writable(args.output)
    fig = diagnostic_figure(run.timeseries, run.snapshots, params, title=args.title or str(args.input))
    save(fig, args.output, formats=(suffix,))


def _cmd_warmup(args):
    """Compile (and cache) every numba kernel by running each stage once on a tiny tissue."""
    import time

    from . import protocols, quantifiers

    t0 = time.perf_counter()
    params = _params(sets=args.set, domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21,
                     t_homeostasis=0.1, t_reconstruction=0.1, dt=0.05, snapshot_every=0.0)
    hom = protocols.homeostasis(params, 0)
    pre, injured = protocols.injure(hom.snapshots[-1], params)
    rec = protocols.reconstruct(pre, injured, params, 0)
    quantifiers.quantify_snapshots(rec.snapshots, params)
    print(f"ecmfate warmup: numba kernels compiled and cached in {time.perf_counter() - t0:.1f} s")


def _cmd_check_config(args):
    """Check workflow config files the way the workflow will (merged in order, later files
    win; lists are replaced whole), naming file and line for YAML errors and misplaced keys."""
    from . import config

    files = args.files or [Path("config/config.yaml")]
    merged = config.load_config_files(files)
    schema = config.find_schema(args.schema)
    try:
        config.check_config(merged, schema)
    except config.ConfigError as exc:
        raise config.ConfigError(config.locate(exc, files)) from None
    print(f"ecmfate check-config: {', '.join(map(str, files))}: ok")


def _epilog() -> str:
    import textwrap

    def table(rows, width):
        return "\n".join(textwrap.fill(text, 96, initial_indent=f"  {key:<{width}s} ",
                                        subsequent_indent=" " * (width + 3)) for key, text in rows)

    codes = table(((str(c), t) for c, t in EXIT_CODES.items()), 4)
    internal = table(INTERNAL_COMMANDS.items(), 12)
    return f"""\
exit status:
{codes}
  The workflow (snakemake) exits 2 for a config that ecmfate's checks refuse, as check-config
  does, and 1 for everything else: Snakemake's own config errors (YAML syntax, a missing
  --configfile) and failed jobs (the job's log holds ecmfate's one-line message).

internal commands (not for everyday use; each has --help):
{internal}

Example: ecmfate homeostasis --chi-l 0.1 --nu-d 1e-3 --seed 1 -o hom.h5
The model, every parameter and its source: docs/model.md. Peurichard et al., J. Theor. Biol. 469
(2019) 127-136, doi:10.1016/j.jtbi.2019.02.017."""


def _cmd_record_run(args):
    from . import reproduction

    configs = args.config or [Path("config/config.yaml")]
    record = reproduction.record_run(args.results, args.record, args.readme, configs, args.paper_config,
                                     wall_seconds=args.wall_seconds, note=args.note, readme_only=args.readme_only)
    c = reproduction.claim_counts(record.claims)
    what = "rewrote" if args.readme_only else f"recorded the run in {args.record} and rewrote"
    meta = record.meta
    study = ("the paper's study" if meta["paper_study"] else
             f"the paper's grid on {len(meta['grid']['seeds'])} of its {meta['paper_seeds']} seeds"
             if meta.get("paper_seeds") else "not the paper's study")
    print(f"ecmfate record-run: {what} the section of {args.readme}: {c['holds']} hold, {c['fails']} fail, "
          f"{c['untestable']} untestable ({study})")


def build_parser() -> argparse.ArgumentParser:
    import textwrap

    from . import __version__

    parser = argparse.ArgumentParser(prog="ecmfate", description="Individual-based model of adipose tissue repair "
                                     "(Peurichard et al. 2019).", epilog=_epilog(), formatter_class=_HelpFormatter)
    parser.add_argument("--version", action="version", version=f"ecmfate {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, help, **kw):
        return sub.add_parser(name, help=help, description=textwrap.fill(help[0].upper() + help[1:] + ".", 96),
                              formatter_class=_HelpFormatter, **kw)

    def internal(name):
        # no help= : argparse leaves the command out of the list of commands (the epilog names it)
        return sub.add_parser(name, description=textwrap.fill(f"Internal: {INTERNAL_COMMANDS[name]}.", 96),
                              formatter_class=_HelpFormatter)

    p = command("init", "write the initial random fibre network")
    _add_common(p, seed=True)
    p.set_defaults(func=_cmd_init)

    p = command("relax", "relax the last snapshot of a file to its constrained energy minimum")
    p.add_argument("input", type=Path)
    _add_common(p, quiet=True)
    p.set_defaults(func=_cmd_relax)

    p = command("info", "summarise a file")
    p.add_argument("input", type=Path)
    p.add_argument("--set", action="append", default=[], help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_info)

    p = command("homeostasis", "grow a tissue at equilibrium from the initial network")
    _add_value(p, "--chi-l", "chi_l", metavar="FRACTION",
               help=f"fraction of linked fibres chi_l (default: {_param_default('chi_l'):g}; the paper's "
                    "tissues: 0.1 regular, 0.35 moderate and dynamic)")
    _add_value(p, "--nu-d", "nu_d", metavar="FREQ",
               help=f"unlinking frequency nu_d of a linked pair, per t_ref (default: {_param_default('nu_d'):g}; "
                    "the paper's tissues: 1e-3 regular, 1e-2 moderate, 1e-1 dynamic)")
    _add_common(p, seed=True, quiet=True)
    p.set_defaults(func=_cmd_homeostasis)

    p = command("injure", "remove the central band |x| <= x_max/2 of the last snapshot")
    p.add_argument("input", type=Path)
    _add_common(p)
    p.set_defaults(func=_cmd_injure)

    p = command("reconstruct", "run the repair phase from an injured tissue")
    p.add_argument("input", type=Path, help="file written by 'ecmfate injure'")
    _add_value(p, "--nu-f", "nu_f", metavar="FREQ",
               help="fibre insemination frequency nu_f* after the injury (default: the value stored in "
                    f"the input file: {_param_default('nu_f'):g} unless set when it was made)")
    _add_value(p, "--p-f", "P_f", metavar="PROB",
               help="linking probability P_f of the new fibres' crossings (default: the value stored "
                    f"in the input file: {_param_default('P_f'):g} unless set when it was made)")
    _add_value(p, "--nu-death", "nu_D", metavar="FREQ",
               help="death frequency nu_D* of the injury-signalling particles (default: the value "
                    f"stored in the input file: {_param_default('nu_D'):g} unless set when it was made)")
    p.add_argument("--quantify", type=Path, default=None, metavar="CSV",
                   help="also write the quantifiers of every snapshot (as 'ecmfate quantify' would) to CSV "
                        "(default: not written)")
    _add_common(p, seed=True, quiet=True)
    p.set_defaults(func=_cmd_reconstruct)

    p = command("quantify", "structural quantifiers of every snapshot, as CSV")
    p.add_argument("input", type=Path)
    p.add_argument("-o", "--output", required=True, type=Path, help="output CSV file (required)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter (repeatable)")
    p.set_defaults(func=_cmd_quantify)

    p = command("diagnose", "diagnostic figure of a run: wound and intact bands over time, "
                "nu_a(X) and its factors at the end of the homeostasis")
    p.add_argument("input", type=Path, help="a homeostasis or reconstruction file")
    p.add_argument("-o", "--output", required=True, type=Path, help="output figure: .png, .pdf or .svg (required)")
    p.add_argument("--title", default="", help="figure title (default: the input path)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a parameter (repeatable)")
    p.set_defaults(func=_cmd_diagnose)

    p = command("check-config", "check workflow config files (file and line for every problem)")
    p.add_argument("files", nargs="*", type=Path,
                   help="config files in --configfile order (default: config/config.yaml)")
    p.add_argument("--schema", type=Path, default=None,
                   help="JSON schema (default: workflow/schemas/config.schema.yaml of this checkout)")
    p.set_defaults(func=_cmd_check_config, set=[])

    p = internal("warmup")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_warmup)

    p = internal("record-run")
    p.add_argument("--config", nargs="+", type=Path, metavar="FILE",
                   help="the config files the run used, in --configfile order (default: config/config.yaml)")
    p.add_argument("--results", type=Path, metavar="DIR", default=Path("results"), help="the run's results folder")
    p.add_argument("--record", type=Path, metavar="DIR", default=Path("docs/last-run"), help="the record's folder")
    p.add_argument("--readme", type=Path, metavar="FILE", default=Path("README.md"),
                   help="the README whose section is rewritten")
    p.add_argument("--paper-config", type=Path, metavar="FILE", default=Path("config/config.yaml"),
                   help="the paper's study, against which the run is compared")
    p.add_argument("--wall-seconds", type=float, metavar="SECONDS", default=None,
                   help="the run's wall time, to keep in run.json (default: not recorded)")
    p.add_argument("--note", default=None, metavar="TEXT",
                   help="a remark kept in run.json and the README (default: none)")
    p.add_argument("--readme-only", action="store_true",
                   help="rewrite the README's section from the record already in --record (no results needed)")
    p.set_defaults(func=_cmd_record_run, set=[])
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .config import ConfigError
    from .io import FileFormatError
    from .params import ParameterError

    try:
        args.func(args)
    except (CLIError, ParameterError, FileFormatError, ConfigError, OSError, ValueError) as exc:
        print(f"ecmfate {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RuntimeError as exc:  # RelaxError and other numerical failures
        print(f"ecmfate {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_NUMERICAL
    except KeyboardInterrupt:
        print(f"ecmfate {args.command}: interrupted; no output written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
