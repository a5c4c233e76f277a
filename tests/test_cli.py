"""The command line: init -> relax -> info, homeostasis -> injure -> reconstruct -> quantify on a
small domain, one-line errors, and bit-identical reruns."""

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from conftest import independent_violations

from ecmfate import io
from ecmfate.cli import main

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
    """`ecmfate relax --set solver_method=lbfgs` on a strained state (the raw initial network) stops at
    the KKT residual tolerance and reports it; an independent computation of the saved state agrees."""
    from ecmfate.mechanics import stationarity_residual

    a, b = tmp_path / "init.h5", tmp_path / "relaxed.h5"
    assert main(["init", "--seed", "4", *SMALL, "-o", str(a)]) == 0
    rc, out, err = run_cli("relax", a, "--set", "solver_method=lbfgs", "--set", "solver_residual_rtol=0.003",
                           "--set", "solver_max_iter=3000", "-o", b)
    assert rc == 0, err
    assert "lbfgs" in out and "converged" in out and "residual <= 0.003" in out
    reported = float(out.split("relative KKT residual ")[1].split(";")[0])
    run = io.read_run(b)
    assert reported <= 0.003 and run.timeseries["relax_residual"][0] == pytest.approx(reported, rel=1e-2)
    assert stationarity_residual(run.snapshots[-1], run.params) <= 0.003 * 1.01
    start = stationarity_residual(io.read_run(a).snapshots[-1], run.params)
    assert start > 0.1  # it was strained


def test_protocol_commands_and_determinism(tmp_path):
    h, i = tmp_path / "hom.h5", tmp_path / "inj.h5"
    assert main(["homeostasis", "--chi-l", "0.35", "--nu-d", "0.1", "--seed", "2", *SMALL, "-o", str(h)]) == 0
    assert main(["injure", str(h), "-o", str(i)]) == 0
    inj = io.read_run(i)
    assert [s.phase for s in inj.snapshots] == ["homeostasis", "injured"]
    outs = []
    for name in ("r1.h5", "r2.h5"):
        r = tmp_path / name
        assert main(["reconstruct", str(i), "--nu-f", "2", "--P-f", "0.5", "--nu-D", "1", "--seed", "5",
                     "-o", str(r)]) == 0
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
    assert rc != 0 and msg in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (Path.cwd() / "x.h5").exists()


def test_reconstruct_refuses_uninjured_input(tmp_path):
    h = tmp_path / "hom.h5"
    assert main(["init", "--seed", "1", *SMALL, "-o", str(h)]) == 0
    rc, out, err = run_cli("reconstruct", h, "--nu-f", "1", "--P-f", "0.1", "--nu-D", "0.5", "--seed", "1",
                           "-o", tmp_path / "r.h5")
    assert rc != 0 and "injure" in err and not (tmp_path / "r.h5").exists()
