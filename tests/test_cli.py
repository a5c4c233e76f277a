"""The command line: init -> relax -> info, homeostasis -> injure -> reconstruct -> quantify on a
small domain, one-line errors, bit-identical reruns, and the conventions of the interface (option
names, old spellings, defaults in the help, --quiet, internal commands, exit codes)."""

import argparse
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from conftest import independent_violations

from ecmfate import io
from ecmfate.cli import EXIT_BAD_INPUT, EXIT_CODES, INTERNAL_COMMANDS, OLD_SPELLINGS, build_parser, main
from ecmfate.params import Params

SMALL = ["--set", "domain_area=144", "--set", "n_fibers=177", "--set", "N_omega=144",
         "--set", "n_cells_target=21", "--set", "t_homeostasis=1.0", "--set", "t_reconstruction=0.5",
         "--set", "snapshot_every=0.25", "--set", "snapshot_times=0.2,0.5"]


def run_cli(*args):
    proc = subprocess.run([sys.executable, "-m", "ecmfate.cli", *map(str, args)], capture_output=True, text=True)
    return proc.returncode, proc.stdout, proc.stderr


def test_init_relax_info(tmp_path):
    a, b = tmp_path / "init.h5", tmp_path / "relaxed.h5"
    assert main(["init", "--seed", "4", *SMALL, "-o", str(a)]) == 0
    assert main(["relax", str(a), "-o", str(b)]) == 0
    run = io.read_run(b)
    s = run.snapshots[-1]
    assert s.n_fibers == 177 and s.n_links > 0
    # constraints recomputed from all pairs (conftest), as recorded; the minimiser lowered the energy
    ov, le = independent_violations(s, run.params)
    assert ov <= 1e-3 and le <= 1e-3
    assert (run.timeseries["max_overlap"][0], run.timeseries["max_link_error"][0]) == pytest.approx((ov, le), abs=1e-12)
    from ecmfate.mechanics import energy
    e_init, e_relaxed = energy(io.read_run(a).snapshots[-1], run.params), energy(s, run.params)
    assert e_relaxed < e_init - 1e-6 * abs(e_init)
    assert run.timeseries["energy"][0] == pytest.approx(e_relaxed, rel=1e-9)  # the record is the saved state's
    assert len(run.timeseries["t"]) == 1
    rc, out, err = run_cli("info", b)
    assert rc == 0 and "177" in out and "snapshot" in out


def test_relax_lbfgs_reaches_the_residual_it_reports(tmp_path):
    """`ecmfate relax` on a strained state (the raw initial network) stops at
    the KKT residual tolerance and reports it; an independent computation of the saved state agrees."""
    from ecmfate.mechanics import stationarity_residual

    a, b = tmp_path / "init.h5", tmp_path / "relaxed.h5"
    assert main(["init", "--seed", "4", *SMALL, "-o", str(a)]) == 0
    rc, out, err = run_cli("relax", a, "--set", "solver_residual_rtol=0.003",
                           "--set", "solver_max_iter=3000", "-o", b)
    assert rc == 0, err
    assert "L-BFGS" in out and "converged" in out and "residual <= 0.003" in out
    reported = float(out.split("relative KKT residual ")[1].split(";")[0])
    run = io.read_run(b)
    assert reported <= 0.003 and run.timeseries["relax_residual"][0] == pytest.approx(reported, rel=1e-2)
    assert stationarity_residual(run.snapshots[-1], run.params) <= 0.003 * 1.01
    start = stationarity_residual(io.read_run(a).snapshots[-1], run.params)
    assert start > 0.1  # it was strained


def test_protocol_commands_and_determinism(tmp_path):
    h, i = tmp_path / "hom.h5", tmp_path / "inj.h5"
    assert main(["homeostasis", "--chi-l", "0.35", "--nu-d", "0.1", "--seed", "2", *SMALL,
                 "-o", str(h)]) == 0
    assert main(["injure", str(h), "-o", str(i)]) == 0
    inj = io.read_run(i)
    assert [s.phase for s in inj.snapshots] == ["homeostasis", "injured"]
    outs = []
    for name in ("r1.h5", "r2.h5"):
        r = tmp_path / name
        assert main(["reconstruct", str(i), "--nu-f", "2", "--p-f", "0.5", "--nu-death", "1",
                     "--seed", "5", "-o", str(r)]) == 0
        outs.append(r)
    r1, r2 = io.read_run(outs[0]), io.read_run(outs[1])
    assert r1.snapshots[0].phase == "homeostasis" and r1.snapshots[1].phase == "injured"
    assert r1.snapshots[-1].phase == "reconstruction" and r1.params.P_f == 0.5 and r1.params.chi_l == 0.35
    assert len(r1.snapshots) == len(r2.snapshots)
    for a, b in zip(r1.snapshots, r2.snapshots):
        assert a.identical_to(b)
    for k in r1.timeseries:
        assert np.array_equal(r1.timeseries[k], r2.timeseries[k], equal_nan=True), k
    for snap in r1.snapshots[1:]:  # every saved state of the run meets the constraints (all pairs, conftest)
        assert max(independent_violations(snap, r1.params)) <= 1e-3, snap.t
    csv = tmp_path / "q.csv"
    assert main(["quantify", str(outs[0]), "-o", str(csv)]) == 0
    df = pd.read_csv(csv)
    assert list(df.columns) == ["t", "phase", "region", "n_cells", "n_fibers", "n_links", "link_fraction", "E",
                                "N_C", "A", "N_E", "upsilon"]
    assert len(df) == 2 * len(r1.snapshots) and df.upsilon.notna().all()
    with h5py.File(outs[0]) as f:
        assert "provenance" in f.attrs and '"seed": 5' in f.attrs["provenance"]


@pytest.mark.parametrize("args, msg", [
    (["relax", "missing.h5", "-o", "x.h5"], "no such file"),
    (["init", "--seed", "1", "--set", "nu_ff=2", "-o", "x.h5"], "did you mean 'nu_f'"),
    (["init", "--seed", "1", "--set", "dt", "-o", "x.h5"], "NAME=VALUE"),
    (["init", "--seed", "1", "--set", "P_f=2", "-o", "x.h5"], "P_f"),
    (["quantify", "missing.h5", "-o", "x.csv"], "no such file"),
])
def test_errors_are_one_line(tmp_path, args, msg):
    rc, out, err = run_cli(*args)
    assert rc == EXIT_BAD_INPUT and msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (Path.cwd() / "x.h5").exists()


def test_reconstruct_refuses_uninjured_input(tmp_path):
    h = tmp_path / "hom.h5"
    assert main(["init", "--seed", "1", *SMALL, "-o", str(h)]) == 0
    rc, out, err = run_cli("reconstruct", h, "--nu-f", "1", "--p-f", "0.1",
                           "--nu-death", "0.5", "--seed", "1", "-o", tmp_path / "r.h5")
    assert rc != 0 and "injure" in err and not (tmp_path / "r.h5").exists()


# ------------------------------------------------------------ conventions of the interface
def _commands(parser=None) -> dict[str, argparse.ArgumentParser]:
    parser = parser or build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _visible(p: argparse.ArgumentParser):
    return [a for a in p._actions if a.help is not argparse.SUPPRESS and a.option_strings]


def test_long_options_are_lower_case_and_never_differ_only_by_case():
    for name, p in _commands().items():
        shown = [o for a in _visible(p) for o in a.option_strings if o.startswith("--")]
        assert all(o == o.lower() for o in shown), (name, shown)
        # two options whose names differ only by case must be one option (an old spelling kept as a
        # hidden alias of the same parameter, e.g. --P-f of --p-f), never two parameters (--nu-d, --nu-D)
        dests = {}
        for a in p._actions:
            for o in a.option_strings:
                dests.setdefault(o.lower(), set()).add(a.dest)
        assert all(len(d) == 1 for d in dests.values()), (name, dests)


@pytest.mark.parametrize("old, new", sorted(OLD_SPELLINGS.items()))
def test_old_spellings_are_hidden_aliases_of_the_new_names(old, new):
    name = "homeostasis" if new in ("--chi-l", "--nu-d") else "reconstruct"
    p = _commands()[name]
    required = ["--seed", "1", "-o", "x.h5"] + (["in.h5"] if name == "reconstruct" else [])
    a, b = p.parse_args([new, "0.3", *required]), p.parse_args([old, "0.3", *required])
    assert vars(a) == vars(b)
    dest = next(x.dest for x in p._actions if new in x.option_strings)
    assert getattr(a, dest) == 0.3 and dest in Params.__dataclass_fields__
    text = p.format_help()
    assert new in text and old not in text


def test_help_states_every_default():
    """Every option that takes a value and is not required says its default: automatically when it has
    one ("(default: X)"), in words when its default comes from elsewhere (the input file, Params)."""
    for name, p in _commands().items():
        fmt = p._get_formatter()
        for a in _visible(p):
            if a.nargs == 0 or a.required or a.dest in ("help", "set"):
                continue
            assert "default" in fmt._expand_help(a), (name, a.option_strings)
    helps = {name: " ".join(p.format_help().split()) for name, p in _commands().items()}
    assert f"(default: {Params().chi_l:g};" in helps["homeostasis"]
    assert f"(default: {Params().nu_d:g};" in helps["homeostasis"]
    assert helps["reconstruct"].count("(default: the value stored in") == 3
    assert "(default: config/config.yaml)" in helps["check-config"]


def test_quiet_silences_progress_and_summary_lines(tmp_path, capsys):
    h, i, r = tmp_path / "h.h5", tmp_path / "i.h5", tmp_path / "r.h5"
    assert main(["homeostasis", "--seed", "1", *SMALL, "-o", str(h)]) == 0
    out = capsys.readouterr()
    assert "[homeostasis] finished" in out.err
    assert main(["homeostasis", "--seed", "1", *SMALL, "-q", "-o", str(tmp_path / "h2.h5")]) == 0
    assert capsys.readouterr() == ("", "")
    assert main(["injure", str(h), "-o", str(i)]) == 0
    assert main(["reconstruct", str(i), "--seed", "1", "--quiet", "-o", str(r)]) == 0
    assert capsys.readouterr() == ("", "")
    assert main(["relax", str(i), "--quiet", "-o", str(tmp_path / "x.h5")]) == 0
    assert capsys.readouterr() == ("", "")
    assert main(["relax", str(i), "-o", str(tmp_path / "y.h5")]) == 0
    assert "relaxed (" in capsys.readouterr().out
    # the quiet run is the same run
    assert io.read_run(h).snapshots[-1].identical_to(io.read_run(tmp_path / "h2.h5").snapshots[-1])


def test_internal_commands_are_not_listed_among_the_user_commands_but_run():
    text = build_parser().format_help()
    listing, epilog = text.split("exit status:")
    for name in INTERNAL_COMMANDS:
        assert name in _commands()
        assert not any(line.split()[:1] == [name] for line in listing.splitlines()), name
        assert name in epilog.split("internal commands")[1]
        rc, out, err = run_cli(name, "--help")
        assert rc == 0 and "Internal:" in out
    assert "    reconstruct" in listing


def test_exit_codes_are_listed_in_the_top_level_help_and_match_the_code(tmp_path):
    text = build_parser().format_help()
    assert "exit status:" in text
    lines = text.split("exit status:")[1].splitlines()
    for code, meaning in EXIT_CODES.items():
        assert any(line.startswith(f"  {code} ") and meaning.split()[0] in line for line in lines), code
    assert "snakemake" in text and "check-config" in text
    # usage errors (argparse) and bad input (ours) share one code, the one the help gives
    assert EXIT_CODES[EXIT_BAD_INPUT].startswith("bad input")
    assert run_cli("reconstruct")[0] == EXIT_BAD_INPUT
    assert run_cli("check-config", tmp_path / "missing.yaml")[0] == EXIT_BAD_INPUT
