"""Reliability drills (docs/reliability.md): bad configs, kill -9 and resume, determinism,
numerical health, bad files, unwritable outputs.

Fast drills (configs, files, numerics, disk) run ecmfate on a small tissue (side 12) in a few
seconds each. The slow ones reuse the session's uninterrupted smoke run (``smoke_run``, shared
with test_workflow.py through tests/workflow_helpers.py) as the reference, and add a copy of it
with one tissue's chain and the tables removed, whose rebuild (with the figures drawn from them) is
killed three times and resumed, and a ``--cores 1`` run of one tissue's reconstructions.
"""

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest

pytest.register_assert_rewrite("workflow_helpers")
from conftest import independent_violations  # noqa: E402
from workflow_helpers import (  # noqa: E402
    ROOT,
    SMOKE,
    SNAKEMAKE,
    clean_copy,
    env,
    expected_outputs,
    planned_outputs,
    share_environment,
    snakemake,
    snakemake_exe,
)

from ecmfate import io  # noqa: E402
from ecmfate.cli import main  # noqa: E402

pytest_plugins = ["workflow_helpers"]

SMALL = ["--set", "domain_area=144", "--set", "n_fibers=177", "--set", "N_omega=144",
         "--set", "n_cells_target=21", "--set", "t_homeostasis=1.0", "--set", "t_reconstruction=0.5",
         "--set", "snapshot_every=0.25", "--set", "snapshot_times=0.2,0.5"]
REC = ["--nu-f", "2", "--p-f", "0.5", "--nu-death", "0.5", "--seed", "3"]


def run_cli(*args, timeout=120, extra_env=None, cwd=None, patch=None):
    """``python -m ecmfate.cli ARGS`` in a real process: (returncode, stdout, stderr). ``patch``
    ({module: {name: value}}): module constants set in that process before the command runs (the
    numerical drills break the minimiser with them)."""
    if patch:
        code = "import importlib, sys\n" + "".join(
            f"setattr(importlib.import_module({mod!r}), {name!r}, {value!r})\n"
            for mod, names in patch.items() for name, value in names.items()) \
            + "from ecmfate.cli import main\nsys.exit(main())\n"
        cmd = [sys.executable, "-c", code]
    else:
        cmd = [sys.executable, "-m", "ecmfate.cli"]
    proc = subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env(**(extra_env or {})), cwd=cwd)
    return proc.returncode, proc.stdout, proc.stderr


PROGRESS = re.compile(r"^\[(homeostasis|reconstruction)\] ")


def one_line_error(rc, err, *needles, code=None):
    """The house contract: non-zero exit, no traceback, and one line on stderr (besides the
    simulation's progress lines) naming ``needles``."""
    lines = [line for line in err.strip().splitlines() if not PROGRESS.match(line)]
    assert rc != 0 and (code is None or rc == code), (rc, err)
    assert "Traceback" not in err and len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small homeostasis (4 t_ref, 21 cells, as the smoke workflow's), its injury and a short
    reconstruction (0.5 t_ref)."""
    d = tmp_path_factory.mktemp("small")
    hom, inj, rec = d / "hom.h5", d / "inj.h5", d / "rec.h5"
    assert main(["homeostasis", "--chi-l", "0.1", "--nu-d", "1e-3", "--seed", "1", *SMALL,
                 "--set", "t_homeostasis=4", "-o", str(hom)]) == 0
    assert main(["injure", str(hom), "-o", str(inj)]) == 0
    assert main(["reconstruct", str(inj), *REC, "-o", str(rec)]) == 0
    return {"hom": hom, "inj": inj, "rec": rec}


# ============================================================== 1. bad configs
# (name, extra --configfile merged over config/config.yaml, text the message must contain,
#  where it must point: "extra.yaml, line N" or "config/config.yaml, line")
BAD_CONFIGS = [
    ("seeds_not_a_list", "seeds: 1\n", "seeds: 1 is not of type array", "extra.yaml, line 1"),
    ("seed_not_integer", "seeds: [1, 2.5]\n", "seeds[1]: 2.5 is not of type integer", "extra.yaml, line 1"),
    ("seed_negative", "seeds: [-1]\n", "seeds[0]: -1 is out of range", "extra.yaml, line 1"),
    ("seed_boolean", "seeds: [true]\n", "seeds[0]: True is not of type integer", "extra.yaml, line 1"),
    ("seeds_empty", "seeds: []\n", "seeds: the list must not be empty", "extra.yaml, line 1"),
    ("seeds_duplicate", "seeds: [1, 1]\n", "seeds: duplicate values", "extra.yaml, line 1"),
    ("unknown_top_level_key", "# more seeds\nsedes: [4]\n", "unknown key 'sedes'", "extra.yaml, line 2"),
    ("unknown_grid_key", "grid:\n  nuf: [1]\n", "unknown key 'nuf' in grid", "extra.yaml, line 2"),
    ("unknown_tissue_key", "tissues:\n  regular: {chi_l: 0.1, nu_d: 1.0e-3, chi: 2}\n",
     "unknown key 'chi' in tissues.regular", "extra.yaml, line 2"),
    ("unknown_figures_key", "figures:\n  snapshot: {}\n", "unknown key 'snapshot' in figures", "extra.yaml, line 2"),
    ("model_misspelt", "model: {nu_ff: 1}\n", "model.nu_ff: unknown model parameter (did you mean 'nu_f'?)",
     "extra.yaml, line 1"),
    ("model_grid_parameter", "model:\n  chi_l: 0.2\n", "model.chi_l: set by 'tissues' or 'grid'",
     "extra.yaml, line 2"),
    ("model_zero_dt", "model:\n  dt: 0\n", "model.dt: must be > 0, got 0", "extra.yaml, line 2"),
    ("model_negative_rate", "model:\n  nu_a: -0.2\n", "model.nu_a: must be >= 0", "extra.yaml, line 2"),
    ("model_number_as_text", "model:\n  nu_a: 1e-3\n", "model.nu_a: '1e-3' is text, not a number",
     "extra.yaml, line 2"),
    ("model_int_not_integer", "model:\n  solver_max_iter: 2.5\n", "model.solver_max_iter: cannot use 2.5",
     "extra.yaml, line 2"),
    ("model_bad_choice", "model:\n  W_cell_law: nematic\n", "model.W_cell_law: must be 'local_nematic' or",
     "extra.yaml, line 2"),
    ("model_cross_field", "model:\n  R_new: 1.0\n", "model.R_new: (1.0) must be <= 'R_max'", "extra.yaml, line 2"),
    ("model_infinite", "model:\n  t_reconstruction: .inf\n", "model.t_reconstruction: cannot use inf",
     "extra.yaml, line 2"),
    ("model_dt_longer_than_phase", "model:\n  dt: 100.0\n", "model.dt: dt = 100 is longer than t_homeostasis",
     "extra.yaml, line 2"),
    ("model_not_a_mapping", "model: [dt, 1]\n", "model: ['dt', 1] is not of type object", "extra.yaml, line 1"),
    ("grid_zero_rate", "grid:\n  nu_f: [0, 1]\n", "grid.nu_f[0]: 0 is out of range", "extra.yaml, line 2"),
    ("grid_negative_rate", "grid:\n  nu_D: [-0.5]\n", "grid.nu_D[0]: -0.5 is out of range", "extra.yaml, line 2"),
    ("grid_probability_above_1", "grid:\n  P_f: [0.2, 1.5]\n", "grid.P_f[1]: 1.5 is out of range",
     "extra.yaml, line 2"),
    ("grid_probability_negative", "grid:\n  P_f: [-0.1]\n", "grid.P_f[0]: -0.1 is out of range",
     "extra.yaml, line 2"),
    ("grid_empty_list", "grid:\n  nu_f: []\n", "grid.nu_f: the list must not be empty", "extra.yaml, line 2"),
    ("grid_no_tissue", "grid:\n  tissue: []\n", "grid.tissue: the list must not be empty", "extra.yaml, line 2"),
    ("grid_undefined_tissue", "grid:\n  tissue: [regular, scarred]\n",
     "grid.tissue[1]: 'scarred' is not defined under 'tissues'", "extra.yaml, line 2"),
    ("grid_duplicates", "grid:\n  P_f: [0.1, 0.2, 0.1]\n", "grid.P_f: duplicate values", "extra.yaml, line 2"),
    ("grid_duplicates_int_float", "grid:\n  nu_f: [1, 2, 1.0]\n", "grid.nu_f: duplicate values",
     "extra.yaml, line 2"),
    ("grid_number_as_text", "grid:\n  nu_f: [1e-3]\n", "grid.nu_f[0]: '1e-3' is not of type number (a number "
     "written as text? YAML reads 1e-3 as a string: write 1.0e-3)", "extra.yaml, line 2"),
    ("grid_infinite", "grid:\n  nu_f: [1, .inf]\n", "grid.nu_f[1]: inf is not a finite number", "extra.yaml, line 2"),
    ("grid_not_a_mapping", "grid: [1, 2]\n", "grid: [1, 2] is not of type object", "extra.yaml, line 1"),
    ("tissue_number_as_text", "tissues:\n  regular: {chi_l: 0.1, nu_d: 1e-3}\n",
     "tissues.regular.nu_d: '1e-3' is not of type number", "extra.yaml, line 2"),
    ("tissue_chi_l_1", "tissues:\n  regular: {chi_l: 1.0, nu_d: 1.0e-3}\n",
     "tissues.regular.chi_l: 1.0 is out of range", "extra.yaml, line 2"),
    ("tissue_missing_key", "tissues:\n  fresh: {chi_l: 0.1}\n", "tissues.fresh: 'nu_d' is a required property",
     "extra.yaml, line 2"),
    ("figure_point_outside_grid", "figures:\n  model: {tissue: regular, nu_f: 3, P_f: 0.5, nu_D: 0.5, seed: 1}\n",
     "figures.model.nu_f: 3 is not in grid.nu_f", "extra.yaml, line 2"),
    ("figure_seed_outside",
     "figures:\n  videos:\n    S1: {tissue: regular, nu_f: 0.25, P_f: 0.2, nu_D: 0.5, seed: 7}\n",
     "figures.videos.S1.seed: 7 is not in seeds", "extra.yaml, line 3"),
    ("figure_row_outside_grid", "figures:\n  snapshots:\n    fig3_regular: {tissue: regular, nu_D: 0.5, seed: 1,\n"
     "                   rows: [[0.25, 0.2], [2, 0.7]]}\n", "figures.snapshots.fig3_regular.rows[1]: 0.7 is not in "
     "grid.P_f", "extra.yaml, line 4"),
    ("figure_tissue_dropped_from_grid", "grid:\n  tissue: [regular]\n",
     "figures.snapshots.fig4_dynamic.tissue: 'dynamic' is not in grid.tissue", "config/config.yaml, line"),
    ("figure_upsilon_tissue", "figures:\n  upsilon:\n    fig9: {tissues: [regular, scarred], nu_D: 0.5}\n",
     "figures.upsilon.fig9.tissues[1]: 'scarred' is not in grid.tissue", "extra.yaml, line 3"),
    ("region_unknown", "region: wounds\n", "region: 'wounds' is not one of ['wound', 'domain']", "extra.yaml, line 1"),
    ("region_wrong_type", "region: 1\n", "region: 1 is not one of", "extra.yaml, line 1"),
    ("video_fps_zero", "figures:\n  video_fps: 0\n", "figures.video_fps: 0 is out of range", "extra.yaml, line 2"),
]


#: the bad configs that also go through the workflow itself (``snakemake -n``): one of each top-level
#: section, and the one whose message points into config/config.yaml (where the merge of the files
#: matters). The Snakefile calls the same check as ``ecmfate check-config`` (workflow/rules/common.smk),
#: so every case of BAD_CONFIGS goes through check-config and these through both; the workflow's line
#: must be check-config's. A Snakemake dry run costs about 5 s, check-config in this process milliseconds.
WORKFLOW_CASES = ("seeds_not_a_list", "unknown_top_level_key", "model_cross_field", "grid_number_as_text",
                  "tissue_missing_key", "figure_row_outside_grid", "figure_tissue_dropped_from_grid",
                  "region_unknown")


def _dry_run(work: Path, files):
    shutil.rmtree(work / "results", ignore_errors=True)
    proc = subprocess.run([SNAKEMAKE, "-n", "--cores", "1", "--configfile", *files], cwd=work, env=env(),
                          capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stdout + proc.stderr, (work / "results").exists()


def _check_config_here(work: Path, files) -> tuple[int, str]:
    """``ecmfate check-config FILES`` in this process, run from ``work``: (exit status, stderr)."""
    import contextlib
    import io as text_io

    err = text_io.StringIO()
    with contextlib.chdir(work), contextlib.redirect_stderr(err), contextlib.redirect_stdout(text_io.StringIO()):
        rc = main(["check-config", *map(str, files)])
    return rc, err.getvalue()


@pytest.fixture(scope="module")
def config_drills(tmp_path_factory):
    """Every BAD_CONFIGS case, and a valid control, through ``ecmfate check-config`` (in this process);
    the WORKFLOW_CASES and the control also as dry runs of the workflow, in two clean copies (two at a
    time). {name: {"check": (rc, stderr), "workflow": (rc, output, results/ made)}}."""
    base = tmp_path_factory.mktemp("configs")
    copies = [clean_copy(base / f"w{i}") for i in range(2)]
    cases = BAD_CONFIGS + [("control_smoke", (ROOT / "config/smoke.yaml").read_text(), "", "")]
    out = {}
    for i, (name, text, _, _) in enumerate(cases):
        work = copies[i % 2]
        extra = work / name / "extra.yaml"
        extra.parent.mkdir()
        extra.write_text(text)
        # from a sub-folder, so that the message's file name can be checked: extra.yaml
        rel = extra.relative_to(work).as_posix()
        rc, err = _check_config_here(work, ["config/config.yaml", rel])
        out[name] = {"check": (rc, err.replace(rel, "extra.yaml")), "rel": rel, "work": work}

    def workflow(name):
        rc, text, results = _dry_run(out[name]["work"], ["config/config.yaml", out[name]["rel"]])
        return name, (rc, text.replace(out[name]["rel"], "extra.yaml"), results)

    t0 = time.monotonic()
    with ThreadPoolExecutor(2) as pool:
        for name, result in pool.map(workflow, [*WORKFLOW_CASES, "control_smoke"]):
            out[name]["workflow"] = result
    out["_seconds"] = time.monotonic() - t0
    return out


@pytest.mark.parametrize("name, text, message, where", BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS])
def test_bad_config_refused_with_one_message(config_drills, name, text, message, where):
    rc, err = config_drills[name]["check"]
    line = one_line_error(rc, err, code=2)
    assert line.startswith("ecmfate check-config: error: "), line
    assert message in line, line
    assert f"[{where}" in line, line


@pytest.mark.parametrize("name", WORKFLOW_CASES)
def test_the_workflow_refuses_a_bad_config_before_any_job_with_check_configs_message(config_drills, name):
    rc, out, results = config_drills[name]["workflow"]
    assert rc == 2, (rc, out)  # the exit status of `ecmfate check-config` for the same problem
    assert not results, "results/ was created"
    assert "Traceback" not in out, out
    lines = [line for line in out.splitlines() if "ecmfate: invalid config:" in line]
    assert len(lines) == 1, out
    checked = config_drills[name]["check"][1].strip().removeprefix("ecmfate check-config: error: ")
    assert lines[0].removeprefix("ecmfate: invalid config: ") == checked, (lines[0], checked)
    assert not any(line.startswith(("rule ", "localrule ", "Job stats")) for line in out.splitlines()), out


def test_bad_config_table_is_large_and_control_passes(config_drills):
    assert len(BAD_CONFIGS) >= 25
    assert set(WORKFLOW_CASES) <= {c[0] for c in BAD_CONFIGS}
    rc, err = config_drills["control_smoke"]["check"]
    assert rc == 0 and err == "", err
    rc, out, _ = config_drills["control_smoke"]["workflow"]
    assert rc == 0 and "invalid config" not in out, out


# Snakemake reads --configfile files itself before the workflow's code runs: a YAML syntax error
# (message without file or line), a missing file (a Python traceback from Snakemake 9.27) and a
# top level that is not a mapping are refused by Snakemake. We check that nothing runs, and that
# `ecmfate check-config` names the file and line.
SNAKEMAKE_PARSED = [
    ("yaml_syntax_error", "grid:\n  nu_f: [1, 2\n", "extra.yaml, line 3, column 1: YAML syntax error"),
    ("yaml_tab_indent", "grid:\n\tnu_f: [1]\n", "extra.yaml, line 2, column 1: YAML syntax error: found character"),
    ("top_level_list", "- seeds\n- 1\n", "extra.yaml: the top level must be a mapping"),
    ("missing_file", None, "extra.yaml: no such config file"),
]


@pytest.mark.parametrize("name, text, message", SNAKEMAKE_PARSED, ids=[c[0] for c in SNAKEMAKE_PARSED])
def test_config_file_errors_refused_and_located_by_check_config(tmp_path, name, text, message):
    work = tmp_path
    for rel in ("Snakefile", "config/config.yaml", "profiles/default/profile.yaml"):
        (work / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, work / rel)
    shutil.copytree(ROOT / "workflow", work / "workflow")
    if text is not None:
        (work / "extra.yaml").write_text(text)
    rc, out, results = _dry_run(work, ["config/config.yaml", "extra.yaml"])
    assert rc != 0 and not results and not (work / "logs").exists(), out
    assert "Job stats" not in out
    rc, stdout, err = run_cli("check-config", "config/config.yaml", "extra.yaml", cwd=work)
    one_line_error(rc, err, message, code=2)


def test_check_config_accepts_shipped_configs_and_locates_keys(tmp_path):
    for shipped in ("config/smoke.yaml", "config/quick.yaml"):
        rc, out, err = run_cli("check-config", "config/config.yaml", shipped, cwd=ROOT)
        assert rc == 0 and "ok" in out, (shipped, err)
    (tmp_path / "x.yaml").write_text("seeds: [1]\nmodel:\n  dt: 0.05\n  nu_ff: 2\n")
    rc, out, err = run_cli("check-config", ROOT / "config/config.yaml", tmp_path / "x.yaml", cwd=ROOT)
    one_line_error(rc, err, "model.nu_ff", "x.yaml, line 4]")


# ========================================================== 4. numerical health
NUMERICAL = [
    # (name, command, extra arguments, text the message must contain, exit code)
    # cells at R_max after one step (t_g = dt), one minimiser iteration, no projection sweep (the constant
    # PROJECTION_ITER set to 0 in the process, PATCHES below; the option solver_projection_iter until issue
    # 29); R_max large enough that the intact half's cells then overlap whatever the draws (since model
    # version 7 the solver options no longer change the random streams, and births alone did not suffice)
    ("solver_starved_overlap", "reconstruct",
     ["--set", "solver_max_iter=1", "--set", "t_g=0.05", "--set", "R_max=1.05"],
     r"reconstruction failed at t = \d+\.\d{4} t_ref \(step \d+\): relax: constraints still violated .*"
     r"max relative overlap", 3),
    ("link_tol_0", "reconstruct", ["--set", "link_tol=0"],
     r"reconstruction failed at t = \d+\.\d{4} t_ref \(step 1\): relax: constraints still violated .*link error", 3),
    ("energy_overflow", "reconstruct", ["--set", "W_ff=1e308"],
     r"reconstruction failed at t = \d+\.\d{4} t_ref \(step 1\): relax: energy or positions are non-finite", 3),
    ("initial_network_link_tol_0", "homeostasis", ["--set", "link_tol=0"],
     r"homeostasis \(relaxation of the initial network\) failed at t = 0\.0000 t_ref: relax: constraints", 3),
    ("relax_link_tol_0", "relax", ["--set", "link_tol=0"], r"relax failed at t = \d+\.\d{4} t_ref: relax: ", 3),
    ("dt_longer_than_phase", "reconstruct", ["--set", "dt=20"],
     r"dt = 20 is longer than t_reconstruction = 0.5: no time step would run", 2),
]


#: module constants set in the drill's process (run_cli's ``patch``)
PATCHES = {"solver_starved_overlap": {"ecmfate.mechanics.constraints": {"PROJECTION_ITER": 0}}}


@pytest.mark.parametrize("name, command, extra, pattern, code", NUMERICAL, ids=[c[0] for c in NUMERICAL])
def test_numerical_failure_is_one_line_with_time_and_no_output(small, tmp_path, name, command, extra, pattern, code):
    out = tmp_path / "out" / "x.h5"
    if command == "reconstruct":
        args = ["reconstruct", small["inj"], *REC]
    elif command == "homeostasis":
        args = ["homeostasis", "--chi-l", "0.1", "--nu-d", "1e-3", "--seed", "1"]
    else:
        args = ["relax", small["rec"]]
    rc, _, err = run_cli(*args, *SMALL, *extra, "-o", out, patch=PATCHES.get(name))
    line = one_line_error(rc, err, code=code)
    assert re.search(pattern, line), line
    assert not out.exists() and (not out.parent.exists() or list(out.parent.iterdir()) == [])


def test_recorded_constraint_health_is_that_of_the_saved_states(small):
    """The time series' max_overlap / max_link_error are those of the saved states, recomputed here
    from all pairs in NumPy (tests/conftest.py, independent of the mechanics kernels), and within
    the tolerances."""
    for key in ("hom", "rec"):
        run = io.read_run(small[key])
        ts = run.timeseries
        # one row per record_every steps, at the last step and at every snapshot, plus the start
        steps = round((4 if key == "hom" else 0.5) / 0.05)
        every = run.params.record_every
        snap_steps = {round((s.t - ts["t"][0]) / 0.05) for s in run.snapshots if s.t > ts["t"][0]}
        recorded = {k for k in range(1, steps + 1) if k % every == 0} | {steps} | snap_steps
        assert every > 1 and len(ts["t"]) == 1 + len(recorded), (len(ts["t"]), sorted(recorded))
        checked = 0
        for snap in run.snapshots:
            rows = np.flatnonzero(np.isclose(ts["t"], snap.t, rtol=0, atol=1e-9))
            if snap.phase == "homeostasis" and key == "rec":  # the pre-injury state: not a row of this run
                continue
            ov, le = independent_violations(snap, run.params)
            assert ov <= run.params.overlap_tol and le <= run.params.link_tol, (key, snap.t, ov, le)
            assert len(rows) == 1, (key, snap.t)
            assert ts["max_overlap"][rows[0]] == pytest.approx(ov, rel=1e-6, abs=1e-12), (key, snap.t)
            assert ts["max_link_error"][rows[0]] == pytest.approx(le, rel=1e-6, abs=1e-12), (key, snap.t)
            checked += 1
        assert checked >= 3 and np.all(np.isfinite(ts["energy"]))
        assert max(ts["max_overlap"].max(), ts["max_link_error"].max()) > 0  # the checks see real numbers


# ================================================================ 5. bad files
def _make_bad(kind: str, good: Path, dest: Path) -> Path:
    if kind == "missing":
        return dest
    if kind == "directory":
        dest.mkdir()
        return dest
    shutil.copy2(good, dest)
    data = good.read_bytes()
    if kind == "empty":
        dest.write_bytes(b"")
    elif kind == "truncated_half":
        dest.write_bytes(data[: len(data) // 2])
    elif kind == "truncated_last_byte":
        dest.write_bytes(data[:-1])
    elif kind == "truncated_header":
        dest.write_bytes(data[:100])
    elif kind == "damaged_object_header":  # size intact, the last snapshot's cells group unreadable
        with h5py.File(good, "r") as f:
            addr = h5py.h5o.get_info(f["snapshots/00001/cells"].id).addr
        dest.write_bytes(data[:addr] + bytes(64) + data[addr + 64:])
    elif kind == "flipped_byte":  # one bit of the injured fibres' positions, as a bad disk sector would
        with h5py.File(good, "r") as f:
            ds = f["snapshots/00001/fibers/Y"]
            addr = ds.id.get_chunk_info(0).byte_offset + 8 * ds.size // 2
        dest.write_bytes(data[:addr] + bytes([data[addr] ^ 0x10]) + data[addr + 1:])
    elif kind == "not_hdf5":
        dest.write_text("t,n_cells\n0,21\n")
    elif kind == "foreign_hdf5":
        dest.unlink()
        with h5py.File(dest, "w") as f:
            f["x"] = np.arange(3)
    else:
        with h5py.File(dest, "r+") as f:
            if kind == "wrong_format":
                f.attrs["format"] = "ecmfate-network/1"
            elif kind == "newer_version":
                f.attrs["format"] = "ecmfate-tissue/2"
            elif kind == "missing_snapshots":
                del f["snapshots"]
            elif kind == "missing_timeseries":
                del f["timeseries"]
            elif kind == "snapshots_not_a_group":
                del f["snapshots"]
                f["snapshots"] = np.arange(3)
            elif kind == "missing_dataset":
                del f["snapshots/00001/cells/X"]
            elif kind == "bad_shape":
                del f["snapshots/00001/cells/R"]
                f["snapshots/00001/cells/R"] = np.zeros(3)
            elif kind == "params_not_json":
                f.attrs["params"] = "{domain_area: 144"
            elif kind == "params_unknown_name":
                f.attrs["params"] = json.dumps({"domain_area": 144.0, "nu_ff": 1})
            elif kind == "no_params":
                del f.attrs["params"]
            elif kind == "no_snapshots":
                for n in list(f["snapshots"]):
                    del f["snapshots"][n]
            else:  # pragma: no cover
                raise ValueError(kind)
    return dest


BAD_FILES = [
    ("missing", "no such file"), ("directory", "is a directory"), ("empty", "empty file"),
    ("truncated_half", "not a readable HDF5 file"), ("truncated_last_byte", "not a readable HDF5 file"),
    ("truncated_header", "not a readable HDF5 file"), ("damaged_object_header", "damaged HDF5 file"),
    ("not_hdf5", "not a readable HDF5 file"), ("foreign_hdf5", "not an ecmfate file (no 'format' attribute)"),
    ("wrong_format", "unknown format 'ecmfate-network/1'"), ("newer_version", "newer than this ecmfate reads"),
    ("missing_snapshots", "missing group '/snapshots'"), ("missing_timeseries", "missing group '/timeseries'"),
    ("snapshots_not_a_group", "'/snapshots' is not a group"), ("missing_dataset", "lacks dataset 'cells/X'"),
    ("bad_shape", "snapshot 00001 is inconsistent"), ("params_not_json", "parameters are not valid JSON"),
    ("params_unknown_name", "'nu_ff'"), ("no_params", "missing attribute 'params'"),
    ("no_snapshots", "holds no snapshots"),
    ("flipped_byte", "corrupted data in snapshot 00001, dataset 'fibers/Y' (checksum mismatch"),
]
READERS = {
    "relax": lambda f, o: ["relax", f, "-o", o],
    "info": lambda f, o: ["info", f],
    "injure": lambda f, o: ["injure", f, "-o", o],
    "reconstruct": lambda f, o: ["reconstruct", f, *REC, "-o", o],
    "quantify": lambda f, o: ["quantify", f, "-o", o],
}


@pytest.mark.parametrize("kind, message", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_file_one_line_error_from_every_reader(small, tmp_path, capsys, kind, message):
    bad = _make_bad(kind, small["inj"], tmp_path / "bad.h5")
    for command, argv in READERS.items():
        out = tmp_path / f"out-{command}.h5"
        capsys.readouterr()
        rc = main([str(a) for a in argv(bad, out)])
        err = capsys.readouterr().err
        if kind == "no_snapshots" and command == "info":  # an empty file is summarised, not refused
            assert rc == 0
            continue
        one_line_error(rc, err, f"ecmfate {command}: error: {bad}", message, code=2)
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if kind == "missing" else ["bad.h5"])


def test_every_dataset_carries_a_checksum_and_a_flipped_byte_is_refused(small, tmp_path):
    """Every dataset of a written file has the Fletcher32 filter; a bit flipped in the data of any
    one of them (a snapshot's or a time series) is refused by read_run, naming file and dataset."""
    good = small["rec"]
    with h5py.File(good, "r") as f:
        names = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        assert names and all(f[n].fletcher32 for n in names)
        where = {n: f[n].id.get_chunk_info(0).byte_offset for n in names if f[n].size}
    data = good.read_bytes()
    picks = ["snapshots/00002/cells/R", "snapshots/00001/links/ell", "timeseries/energy", "timeseries/n_cells"]
    for n in picks:
        bad = tmp_path / f"{n.replace('/', '_')}.h5"
        bad.write_bytes(data[:where[n]] + bytes([data[where[n]] ^ 0x01]) + data[where[n] + 1:])
        with pytest.raises(io.FileFormatError, match=re.escape(str(bad)) + ".*corrupted data in .*checksum") as e:
            io.read_run(bad)
        assert "\n" not in str(e.value) and n.split("/")[-1] in str(e.value)
    assert io.read_run(good).snapshots


def test_bad_files_in_real_processes(small, tmp_path):
    """A real process per (file kind, command) on a diagonal of the table: the stderr a user sees."""
    commands = list(READERS)
    for i, (kind, message) in enumerate(BAD_FILES):
        if kind == "no_snapshots":
            continue
        bad = _make_bad(kind, small["inj"], tmp_path / f"{kind}.h5")
        command = commands[i % len(commands)]
        rc, _, err = run_cli(*READERS[command](bad, tmp_path / f"{kind}-out.h5"))
        one_line_error(rc, err, f"ecmfate {command}: error:", message, code=2)
        assert not (tmp_path / f"{kind}-out.h5").exists()


# ======================================================================= 6. disk
WRITERS = {
    "init": lambda s, o: ["init", "--seed", "1", *SMALL, "-o", o],
    "relax": lambda s, o: ["relax", s["rec"], "-o", o],
    "homeostasis": lambda s, o: ["homeostasis", "--seed", "1", *SMALL, "-o", o],
    "injure": lambda s, o: ["injure", s["hom"], "-o", o],
    "reconstruct": lambda s, o: ["reconstruct", s["inj"], *REC, *SMALL, "-o", o],
    "quantify": lambda s, o: ["quantify", s["rec"], "-o", o],
}


@pytest.mark.parametrize("where", ["under_a_file", "deep_under_a_file", "is_a_directory"])
def test_unwritable_output_refused_by_every_writer(small, tmp_path, capsys, where):
    blocker = tmp_path / "blocker"
    blocker.write_text("a regular file\n")
    target = {"under_a_file": blocker / "x.h5", "deep_under_a_file": blocker / "a" / "b" / "x.h5",
              "is_a_directory": tmp_path}[where]
    message = "is a directory" if where == "is_a_directory" else f"{blocker}' is a file, not a directory"
    for command, argv in WRITERS.items():
        capsys.readouterr()
        rc = main([str(a) for a in argv(small, target)])
        one_line_error(rc, capsys.readouterr().err, f"ecmfate {command}: error:", message, code=2)
    assert blocker.read_text() == "a regular file\n"


def test_unwritable_output_refused_before_the_simulation(small, tmp_path):
    """A reconstruction of 10^4 t_ref (hours) is refused at once: the check precedes the simulation."""
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    t0 = time.monotonic()
    rc, _, err = run_cli("reconstruct", small["inj"], *REC, *SMALL, "--set", "t_reconstruction=10000",
                         "-o", blocker / "out.h5", timeout=60)
    one_line_error(rc, err, "cannot create output folder", "is a file, not a directory", code=2)
    assert time.monotonic() - t0 < 30


def _unshare_available() -> bool:
    if not shutil.which("unshare") or os.geteuid() != 0:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt && umount /mnt"],
                           capture_output=True)
    return probe.returncode == 0


MOUNTS = _unshare_available()  # root with `unshare -m`: also drill a real read-only / full tmpfs


def _in_private_mount(tmp_path, options, argv):
    """Run ``ecmfate ARGV`` with ``tmp_path/mnt`` a private tmpfs mounted with ``options``; returns
    (rc, stderr, listing of the mount after the command)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    cmd = " ".join(f"'{a}'" for a in [sys.executable, "-m", "ecmfate.cli", *map(str, argv)])
    script = (f"mount -t tmpfs -o {options} tmpfs '{mnt}' || exit 99; {cmd}; rc=$?; "
              f"ls -A '{mnt}' > '{tmp_path}/listing'; exit $rc")
    proc = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, env=env(),
                          timeout=120)
    assert proc.returncode != 99, proc.stderr
    return proc.returncode, proc.stderr, (tmp_path / "listing").read_text().split()


def test_read_only_output_folder_refused_before_the_simulation(small, tmp_path, read_only_dir):
    """A folder this user cannot write into (permission bits; for root the immutable attribute,
    and a read-only tmpfs where `unshare -m` works): refused at once, nothing left."""
    ro, how = read_only_dir
    long_run = ["reconstruct", small["inj"], *REC, *SMALL, "--set", "t_reconstruction=10000"]
    t0 = time.monotonic()
    rc, _, err = run_cli(*long_run, "-o", ro / "out.h5", timeout=60)
    one_line_error(rc, err, f"output folder '{ro}' is not writable", code=2)
    assert list(ro.iterdir()) == [] and time.monotonic() - t0 < 30
    if MOUNTS:
        rc, err, listing = _in_private_mount(tmp_path, "ro,size=64k", [*long_run, "-o", tmp_path / "mnt" / "out.h5"])
        one_line_error(rc, err, "is not writable: Read-only file system", code=2)
        assert listing == []


def _fsize_limited(limit):
    """preexec_fn: files of this process may not grow beyond ``limit`` bytes (EFBIG, "File too
    large", once SIGXFSZ is ignored): a full disk for one process, which works as root too."""
    import resource

    def preexec():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


def test_disk_full_leaves_no_file(small, tmp_path):
    """A full disk is only found when the file is written (after the simulation): one line, and
    neither the output nor a temporary file is left (file-size limit; and a 16 kB tmpfs where
    `unshare -m` works)."""
    out = tmp_path / "out" / "out.h5"
    proc = subprocess.run([sys.executable, "-m", "ecmfate.cli", "reconstruct", str(small["inj"]), *REC, *SMALL,
                           "-o", str(out)], capture_output=True, text=True, env=env(), timeout=120,
                          preexec_fn=_fsize_limited(16384))
    one_line_error(proc.returncode, proc.stderr, f"cannot write '{out}'", "File too large", code=2)
    assert list(out.parent.iterdir()) == []
    assert small["rec"].stat().st_size > 16384  # the limit is below the file's size
    if MOUNTS:
        rc, err, listing = _in_private_mount(tmp_path, "size=16k", ["reconstruct", small["inj"], *REC, *SMALL,
                                                                    "-o", tmp_path / "mnt" / "out.h5"])
        one_line_error(rc, err, "cannot write", "No space left on device", code=2)
        assert listing == []


# ===================================================== 2b. one command killed
def _wait_for(predicate, timeout, proc=None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate():
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def test_reconstruct_killed_mid_simulation_leaves_nothing(small, tmp_path):
    out = tmp_path / "out" / "rec.h5"
    log = tmp_path / "rec.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "ecmfate.cli", "reconstruct", str(small["inj"]), *REC,
                                 *SMALL, "--set", "t_reconstruction=1000", "-o", str(out)], stderr=fh, env=env())
    try:
        # the first progress line comes after 5 s of simulation
        assert _wait_for(lambda: "t_ref" in log.read_text(), 60, proc), log.read_text()
    finally:
        proc.kill()
        proc.wait()
    assert out.parent.is_dir() and list(out.parent.iterdir()) == []


def test_reconstruct_killed_while_writing_leaves_no_output_and_rerun_sweeps_temp(small, tmp_path):
    """kill -9 inside the write (held open by a patched fsync): the target never appears, the
    temporary file names its dead writer, and the next write to the target removes it."""
    out = tmp_path / "out" / "rec.h5"
    flag = tmp_path / "writing"
    code = ("import os, sys, time\n"
            "real = os.fsync\n"
            "def slow(fd):\n"
            f"    open({str(flag)!r}, 'w').close()\n"
            "    time.sleep(60)\n"
            "os.fsync = slow\n"
            "from ecmfate.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    proc = subprocess.Popen([sys.executable, "-c", code, "reconstruct", str(small["inj"]), *REC, *SMALL,
                             "-o", str(out)], stderr=subprocess.DEVNULL, env=env())
    try:
        assert _wait_for(flag.exists, 120, proc)
    finally:
        proc.kill()
        proc.wait()
    left = [p.name for p in out.parent.iterdir()]
    assert left == [f".rec.h5.{proc.pid}@{socket.gethostname()}.tmp"], left
    # a live writer's temporary file and another host's are never touched
    other = out.parent / f".rec.h5.{os.getpid()}@{socket.gethostname()}.tmp"
    remote = out.parent / ".rec.h5.1@another-host.tmp"
    other.write_bytes(b"")
    remote.write_bytes(b"")
    rc, _, err = run_cli("reconstruct", small["inj"], *REC, *SMALL, "-o", out)
    assert rc == 0, err
    assert sorted(p.name for p in out.parent.iterdir()) == sorted([other.name, remote.name, "rec.h5"])
    assert io.read_run(out).snapshots[-1].phase == "reconstruction"


# every atomic writer of ecmfate, as a line of Python writing to OUT (a pathlib.Path)
ATOMIC_WRITERS = {
    "hdf5": "from ecmfate import io; from ecmfate.params import Params; from ecmfate.state import Tissue\n"
            "io.write_run(OUT, Params(), [Tissue(box_length=Params().box_length)])",
    "csv": "import pandas as pd; from ecmfate.tables import write_csv_atomic\n"
           "write_csv_atomic(pd.DataFrame({'a': [1, 2]}), OUT)",
    "text": "from ecmfate.tables import write_text_atomic\nwrite_text_atomic('# Table 1\\n', OUT)",
    "png": "import matplotlib.pyplot as plt; from ecmfate.plotting.style import save\n"
           "save(plt.figure(figsize=(1, 1)), OUT, formats=('png',))",
    "pdf": "import matplotlib.pyplot as plt; from ecmfate.plotting.style import save\n"
           "save(plt.figure(figsize=(1, 1)), OUT, formats=('pdf',))",
    "mp4": "import numpy as np; from ecmfate.params import Params; from ecmfate.state import Tissue\n"
           "from ecmfate.plotting.video import render_video\n"
           "P = Params(domain_area=144.0, n_fibers=4, N_omega=144)\n"
           "T = Tissue(box_length=P.box_length, Y=[[0, 0], [1, 1], [2, 0], [-2, 1]], theta=[0, 1, -1, 0.5], t=1.0,"
           " phase='homeostasis')\n"
           "render_video(T, [T.with_phase('reconstruction', 1.5)], ([0.0, 0.5], [1.0, 0.5]), P, OUT, fps=2, dpi=40)",
}
TARGETS = {"hdf5": "x.h5", "csv": "x.csv", "text": "x.md", "png": "x.png", "pdf": "x.pdf", "mp4": "x.mp4"}


@pytest.mark.parametrize("writer", list(ATOMIC_WRITERS))
def test_writer_killed_before_the_rename_leaves_a_named_temp_that_the_next_write_sweeps(tmp_path, writer):
    """kill -9 at the last moment of every atomic writer (os.replace patched to kill the process):
    no target, one temporary file whose name (io.temp_path) gives the target and the dead writer;
    the next write of the same target removes it."""
    out = tmp_path / "out" / TARGETS[writer]
    src = str(Path(io.__file__).resolve().parents[1])  # the ecmfate this test imports
    code = (f"import os, signal, sys\nsys.path.insert(0, {src!r})\nfrom pathlib import Path\nOUT = Path(sys.argv[1])\n"
            "os.replace = lambda a, b: os.kill(os.getpid(), signal.SIGKILL)\n" + ATOMIC_WRITERS[writer] + "\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stderr=subprocess.PIPE, text=True, env=env())
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL, err
    left = [p.name for p in out.parent.iterdir()]
    assert len(left) == 1 and not out.exists(), left
    owner = io.parse_temp_name(left[0])
    assert owner == (out.name, proc.pid, socket.gethostname(), "tmp"), left
    assert (out.parent / left[0]).stat().st_size > 0  # it was written, only not renamed
    # the same write again (in this process): the stale file is swept, the target appears
    exec(ATOMIC_WRITERS[writer], {"OUT": out})
    assert [p.name for p in out.parent.iterdir()] == [out.name]


def test_process_killed_inside_the_writability_probe_leaves_a_probe_that_the_next_write_sweeps(tmp_path):
    """kill -9 between creating and removing check_writable's probe (os.close patched): the probe's
    name (io.temp_path, kind "probe") gives the dead writer; the next write of the target removes it."""
    out = tmp_path / "out" / "x.csv"
    out.parent.mkdir()
    src = str(Path(io.__file__).resolve().parents[1])
    code = (f"import os, signal, sys\nsys.path.insert(0, {src!r})\nfrom ecmfate import io\n"
            "os.close = lambda fd: os.kill(os.getpid(), signal.SIGKILL)\nio.check_writable(sys.argv[1])\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stderr=subprocess.PIPE, text=True, env=env())
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL, err
    left = [p.name for p in out.parent.iterdir()]
    assert len(left) == 1 and io.parse_temp_name(left[0]) == (out.name, proc.pid, socket.gethostname(), "probe"), left
    exec(ATOMIC_WRITERS["csv"], {"OUT": out})
    assert [p.name for p in out.parent.iterdir()] == [out.name]


def test_temp_names_are_recognised_and_nothing_else_is():
    host = socket.gethostname()
    for target, ext in [("x.h5", ""), ("fig.a.b.png", "png"), ("v.mp4", ".mp4"), ("seed~1.csv", "")]:
        name = io.temp_path(Path("/some/dir") / target, ext=ext).name
        assert io.parse_temp_name(name) == (target, os.getpid(), host, "tmp"), name
        assert name.startswith(f".{target}.") and name.endswith(f".tmp.{ext.lstrip('.')}" if ext else ".tmp")
    assert io.parse_temp_name(io.temp_path("a/x.h5", "probe").name).kind == "probe"
    assert io.parse_temp_name(".x.h5.12@node1.cluster.org.tmp") == ("x.h5", 12, "node1.cluster.org", "tmp")
    for other in ["x.h5", ".x.h5", ".x.h5.tmp", ".x.h5.abc@h.tmp", ".x.png.k2j3h4g5.tmp.png", ".numba_warm.done",
                  "x.h5.12@h.tmp", ".x.h5.12@h.tmpx"]:
        assert io.parse_temp_name(other) is None, other
    with pytest.raises(ValueError, match="kind"):
        io.temp_path("x.h5", "junk")


# ============================================================ result checks
def check_results(work: Path):
    """(problems, temporary files) of every file under results/: each .h5 opens with
    ecmfate.io.read_run, each CSV parses, PNG/PDF/MP4 files are complete."""
    problems, temps = [], []
    for p in sorted((work / "results").rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(work).as_posix()
        if io.is_temp_name(p.name):
            temps.append(rel)
            continue
        try:
            data = p.read_bytes()
            if p.name.startswith(".") and p.name != ".numba_warm.done":
                raise AssertionError("hidden file that is not an ecmfate temporary file (io.temp_path)")
            if p.suffix == ".h5":
                assert io.read_run(p).snapshots
            elif p.suffix == ".csv":
                assert len(pd.read_csv(p)) > 0
            elif p.suffix == ".png":
                assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[-8:-4] == b"IEND", "PNG without IEND"
            elif p.suffix == ".pdf":
                assert data[:5] == b"%PDF-" and b"%%EOF" in data[-32:], "PDF without %%EOF"
            elif p.suffix == ".mp4":
                assert data[4:8] == b"ftyp" and b"moov" in data, "MP4 without moov"
            elif p.suffix == ".md":
                assert data.strip()
            elif p.name != ".numba_warm.done":
                raise AssertionError("unexpected file")
        except Exception as exc:  # noqa: BLE001 - every failure is a finding
            problems.append(f"{rel}: {type(exc).__name__}: {exc}")
    return problems, temps


ENVIRONMENT_PROVENANCE = ("created", "git_commit", "numba_threads", "python", "numpy", "numba", "h5py", "platform")


def h5_differences(a: Path, b: Path) -> list[str]:
    """Differences between two ecmfate files: every dataset bit for bit, every attribute
    (the provenance record without what describes the run's moment and environment: its 'created'
    time, git state, thread count and interpreter/library versions and platform; two virtualenvs of one
    checkout can be built by different interpreters, e.g. pyenv's python3 and /usr/bin/python3, and a
    numerical effect of that shows in the datasets)."""
    def flat(path):
        out = {}
        with h5py.File(path, "r") as f:
            def attrs(name, obj):
                for k, v in obj.attrs.items():
                    if k == "provenance":
                        v = {kk: vv for kk, vv in json.loads(v).items()
                             if kk not in ENVIRONMENT_PROVENANCE}
                    out[f"{name}@{k}"] = repr(v)
            attrs("/", f)

            def visit(name, obj):
                attrs(name, obj)
                if isinstance(obj, h5py.Dataset):
                    arr = obj[()]
                    out[name] = (arr.dtype.str, arr.shape, np.ascontiguousarray(arr).tobytes())
            f.visititems(visit)
        return out

    fa, fb = flat(a), flat(b)
    diffs = [f"only in one file: {k}" for k in sorted(set(fa) ^ set(fb))]
    diffs += [k for k in sorted(set(fa) & set(fb)) if fa[k] != fb[k]]
    return diffs


def data_differences(ref: Path, other: Path, files) -> list[str]:
    out = []
    for rel in files:
        a, b = ref / rel, other / rel
        if not b.is_file():
            out.append(f"{rel}: missing")
        elif a.suffix == ".h5":
            out += [f"{rel}: {d}" for d in h5_differences(a, b)]
        elif a.read_bytes() != b.read_bytes():
            out.append(f"{rel}: bytes differ")
    return out


def data_files(work: Path) -> list[str]:
    return sorted(p.relative_to(work).as_posix() for ext in ("h5", "csv", "md")
                  for p in (work / "results").rglob(f"*.{ext}") if not p.name.startswith("."))


# ================================================================ 2. kill -9 and resume
def _processes_in(work: Path) -> list[int]:
    """PIDs of processes whose working directory is inside ``work`` (what a kill left running)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if Path(os.readlink(d / "cwd")).is_relative_to(work):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _running_jobs(work: Path, t_start: float):
    """Jobs that have started (log file created) and not finished (an output missing):
    {stage: [log paths]}."""
    out = {"simulation": [], "aggregation": [], "figure": []}
    for log in (work / "logs/reconstruction").rglob("*.log"):
        target = work / "results/reconstruction" / log.relative_to(work / "logs/reconstruction")
        if not target.with_suffix(".h5").exists():
            out["simulation"].append(log)
    log = work / "logs/tables/upsilon.log"
    if log.exists() and not (work / "results/tables/upsilon.csv").exists():
        out["aggregation"].append(log)
    for log in (work / "logs/figures").glob("*.log"):
        stem = work / "results/figures" / log.stem
        if log.stat().st_mtime >= t_start and not all(stem.with_suffix(e).exists() for e in (".pdf", ".png")):
            out["figure"].append(log)
    return out


def _status(work: Path) -> dict[str, str]:
    proc = snakemake(work, "--summary", "--cores", "1", *SMOKE)
    status = {}
    for line in proc.stdout.splitlines()[1:]:
        parts = line.split("\t")
        if len(parts) >= 5:
            status[parts[0]] = parts[4]
    return status


def _marked_incomplete(work: Path) -> set[str]:
    """Outputs Snakemake marked as incomplete (a job started and did not finish): the names of
    the marker files under .snakemake/incomplete are the url-safe base64 of the output path,
    split into '@'-prefixed chunks where longer than the file system's name limit."""
    import base64

    root = work / ".snakemake/incomplete"
    out = set()
    for marker in root.rglob("*") if root.is_dir() else []:
        if marker.is_file() and marker.name != "migration_underway":
            parts = marker.relative_to(root).parts
            code = "".join(part.removeprefix("@") for part in parts)
            try:
                out.add(base64.urlsafe_b64decode(code).decode())
            except ValueError:
                pass
    return out


def _stat(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_mtime_ns, st.st_size


def _run_and_kill(work: Path, stage: str, delay: float, stale: dict | None = None) -> dict:
    """Start the smoke workflow, kill -9 its whole process group once a job of ``stage`` has run
    for ``delay`` seconds, and take stock. ``stale``: {file: (mtime_ns, size)} of the copy's files that
    were planned when the drill began (old figures drawn from the removed tissue). One of them not
    rewritten since and planned again is waiting for its inputs to be redone: not complete (Snakemake's
    --summary calls it "ok"). Once its inputs are back, bit for bit the same, Snakemake no longer plans
    it (it compares their checksums): complete."""
    stale = stale or {}
    rec = {"stage": stage}
    if (work / ".snakemake/locks").is_dir() and any((work / ".snakemake/locks").iterdir()):
        rec["locked"] = snakemake(work, "-n", "--cores", "1", *SMOKE, check=False).returncode != 0
        snakemake(work, "--unlock", *SMOKE)
    t_start = time.time()
    seen = {}
    with open(work / f"kill-{stage}.out", "w") as fh:
        proc = subprocess.Popen([snakemake_exe(work), "--cores", "2", *SMOKE], cwd=work, env=env(), stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
        hit = None
        while proc.poll() is None and hit is None:
            now = time.monotonic()
            enough = stage != "simulation" or sum(p.stat().st_mtime >= t_start for p in
                                                  (work / "results/reconstruction").rglob("*.h5")) >= 3
            for log in _running_jobs(work, t_start)[stage] if enough else []:
                seen.setdefault(log, now)
                if now - seen[log] >= delay:
                    hit = log
            if hit is None:
                time.sleep(0.02)
        running = _running_jobs(work, t_start) if hit else {}
        if hit:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    rec["hit"] = hit.relative_to(work).as_posix() if hit else None
    rec["running_at_kill"] = {k: [p.relative_to(work).as_posix() for p in v] for k, v in running.items()}
    time.sleep(0.5)
    rec["left_running"] = _processes_in(work)
    rec["problems"], rec["temps"] = check_results(work)
    if stage == "simulation":  # a plain rerun right after kill -9 finds the stale lock
        proc = snakemake(work, "--cores", "2", *SMOKE, check=False)
        rec["rerun_without_unlock"] = (proc.returncode, "cannot be locked" in proc.stdout + proc.stderr)
    snakemake(work, "--unlock", *SMOKE)
    status = _status(work)
    rec["marked_incomplete"] = _marked_incomplete(work)
    rec["planned"] = planned_outputs(work, *SMOKE)
    rec["complete"] = {f for f, s in status.items()
                       if s == "ok" and (work / f).is_file() and f not in rec["marked_incomplete"]
                       and not (f in rec["planned"] and _stat(work / f) == stale.get(f))}
    rec["stat"] = {f: _stat(work / f) for f in rec["complete"]}
    return rec


#: what the kill drill removes from a copy of the finished smoke run and has the workflow redo: one
#: tissue's whole chain (homeostasis, injury, reconstructions, quantifiers) and the tables made from the
#: whole grid; Snakemake itself redoes the figures and videos drawn from them (their inputs are newer), and
#: keeps the others and the other tissues' simulations, as a resumed study finds them
KILL_DRILL_REDO = tuple(f"results/{stage}/regular" for stage in ("homeostasis", "injured", "reconstruction",
                                                                "quantifiers")) + ("results/tables",)
#: figures of the smoke run drawn from neither the regular tissue nor the tables: the drill must keep them
KILL_DRILL_KEEPS = ("results/figures/fig4_dynamic.png", "results/figures/diagnostics/fig4_dynamic_I.png",
                    "results/figures/figA1_potential.png", "results/figures/figA2_pic.png",
                    "results/figures/figA3_psi.png")


def resumable_copy(ref: Path, dest: Path, redo=KILL_DRILL_REDO) -> Path:
    """A clean copy holding the finished run ``ref`` with the folders ``redo`` (under results/) removed:
    its results, logs, Snakemake's records (.snakemake/metadata) and JIT cache copied with their times,
    and its virtualenv linked, so that the simulations' commands are the ones Snakemake recorded (they
    name the interpreter; another virtualenv would rerun them all). The figure rules name the package
    files by paths relative to the working directory, so the copy's figures are up to date where their
    inputs are. Snakemake then plans exactly the removed outputs and what is made from them."""
    work = clean_copy(dest)
    for name in ("results", "logs", ".snakemake/metadata", ".numba_cache"):
        shutil.copytree(ref / name, work / name, symlinks=True, dirs_exist_ok=True)
    (work / ".venv").symlink_to(ref / ".venv", target_is_directory=True)
    (work / "results/report.html").unlink(missing_ok=True)  # `make figures`'s report, no workflow output
    for folder in redo:
        rel = Path(folder).relative_to("results")
        for gone in (work / folder, work / "logs" / rel, work / "logs/benchmarks" / rel):
            shutil.rmtree(gone, ignore_errors=True)
    return work


@pytest.fixture(scope="module")
def kill_drill(smoke_run, tmp_path_factory):
    """The smoke workflow killed (-9, whole process group) mid-simulation, mid-aggregation and
    mid-figure, each time resumed with the same command, then run to the end; it starts from the
    finished smoke run with KILL_DRILL_REDO removed (:func:`resumable_copy`), a study partly done."""
    ref = smoke_run[0]
    work = resumable_copy(ref, tmp_path_factory.mktemp("killed"))
    t_seeded = time.time()
    planned_at_start = planned_outputs(work, *SMOKE)
    stale = {f: _stat(work / f) for f in planned_at_start if (work / f).is_file()}
    t0 = time.monotonic()
    # a smoke reconstruction job lives ~1-3 s (start-up included) on an idle machine: kill it 0.2 s in
    records = [_run_and_kill(work, stage, delay, stale)
               for stage, delay in (("simulation", 0.2), ("aggregation", 0.0), ("figure", 0.3))]
    snakemake(work, "--unlock", *SMOKE)
    final = snakemake(work, "--cores", "2", *SMOKE, check=False)
    seconds = time.monotonic() - t0
    (work / "kill_drill.json").write_text(json.dumps({"seconds": seconds, "records": [
        {k: (sorted(v) if isinstance(v, set) else v) for k, v in r.items() if k != "stat"} for r in records]},
        indent=1, default=str))
    return {"work": work, "ref": ref, "records": records, "final": final, "seconds": seconds,
            "t_seeded": t_seeded, "planned_at_start": planned_at_start}


@pytest.mark.slow
def test_kill_points_hit_the_intended_stage(kill_drill):
    for rec in kill_drill["records"]:
        assert rec["hit"], f"no {rec['stage']} job was caught running"
        assert rec["running_at_kill"][rec["stage"]], rec
        assert rec["left_running"] == [], f"processes survived the kill: {rec['left_running']}"
    # after kill -9 Snakemake's lock is stale: the same command is refused until `--unlock`
    assert kill_drill["records"][0]["rerun_without_unlock"] == (1, True)


@pytest.mark.slow
def test_after_each_kill_every_result_file_is_complete(kill_drill):
    for rec in kill_drill["records"]:
        assert rec["problems"] == [], (rec["stage"], rec["problems"])
        # a writer killed in its last milliseconds may leave its temporary file: it must name a dead
        # writer on this host (so the next write of its target sweeps it) and a target to be redone
        for t in rec["temps"]:
            owner = io.parse_temp_name(Path(t).name)
            assert owner.host == socket.gethostname() and not io._pid_alive(owner.pid), (rec["stage"], t)
            assert (Path(t).parent / owner.target).as_posix() in rec["planned"], (rec["stage"], t)


@pytest.mark.slow
def test_resume_plans_only_unfinished_jobs_and_keeps_finished_files(kill_drill):
    work = kill_drill["work"]
    expected = set(expected_outputs(work))
    for rec in kill_drill["records"]:
        assert rec["complete"], rec["stage"]
        assert not (rec["planned"] & rec["complete"]), sorted(rec["planned"] & rec["complete"])
        missing = {f for f in expected if f not in rec["complete"]}
        assert missing <= rec["planned"], sorted(missing - rec["planned"])
        # the interrupted job is among the planned ones
        hit_output = {"simulation": lambda h: h.replace("logs/", "results/", 1).replace(".log", ".h5"),
                      "aggregation": lambda h: "results/tables/upsilon.csv",
                      "figure": lambda h: h.replace("logs/", "results/", 1).replace(".log", ".png")}
        assert hit_output[rec["stage"]](rec["hit"]) in rec["planned"], rec["hit"]
        # no file that was complete at the kill was written again by any later run
        changed = [f for f, st in rec["stat"].items() if _stat(work / f) != st]
        assert changed == [], changed


@pytest.mark.slow
def test_resumed_run_completes_with_readable_results(kill_drill):
    work, final = kill_drill["work"], kill_drill["final"]
    assert final.returncode == 0, final.stdout[-3000:] + final.stderr[-3000:]
    missing = [f for f in expected_outputs(work) if not (work / f).is_file()]
    assert missing == []
    problems, temps = check_results(work)
    assert problems == []
    assert temps == []
    assert snakemake(work, "-n", "--cores", "1", *SMOKE).stdout.count("Job stats") == 0


@pytest.mark.slow
def test_the_drill_redoes_what_was_removed_and_nothing_else(kill_drill):
    """The copy the drill starts from plans the removed tissue's chain, the tables and the figures drawn
    from them, and none of the simulations or figures it kept (a copied clone's figures stay up to date:
    the figure rules' inputs are not recorded by the clone's absolute path)."""
    planned = kill_drill["planned_at_start"]
    outside = sorted(f for f in planned if f.startswith("results/") and not f.startswith(KILL_DRILL_REDO)
                     and not f.startswith(("results/figures/", "results/videos/")))
    assert outside == []
    assert "results/homeostasis/regular/seed~1.h5" in planned
    assert len([f for f in planned if f.startswith("results/reconstruction/")]) == 8
    assert {"results/tables/upsilon.csv", "results/figures/fig1_model.png", "results/figures/fig3_regular.png",
            "results/figures/fig5_upsilon_regular.png"} <= planned
    assert not planned & set(KILL_DRILL_KEEPS), sorted(planned & set(KILL_DRILL_KEEPS))
    assert all((kill_drill["ref"] / f).is_file() for f in KILL_DRILL_KEEPS)


@pytest.mark.slow
def test_resumed_run_equals_uninterrupted_run(kill_drill):
    ref, work = kill_drill["ref"], kill_drill["work"]
    files = data_files(ref)
    # 3 homeostases, 3 injuries, 24 reconstructions (the videos reuse grid runs since issue 11)
    assert len([f for f in files if f.endswith(".h5")]) >= 3 + 3 + 24
    assert data_differences(ref, work, files) == []
    # and the files compared are, for the removed tissue and the tables, the drill's own, not copies
    redone = [f for f in files if f.startswith(KILL_DRILL_REDO)]
    assert len([f for f in redone if f.endswith(".h5")]) == 1 + 1 + 8
    assert [f for f in redone if (work / f).stat().st_mtime < kill_drill["t_seeded"]] == []


# =============================================================== 3. determinism
@pytest.mark.slow
def test_cores_1_equals_cores_2(smoke_run, tmp_path_factory):
    """One tissue's homeostasis, injury and two of its reconstructions (both ν_f* and both P_f of the
    smoke grid) with their quantifiers, with `--cores 1` (a subset of the smoke grid, for time) against
    the `--cores 2` smoke run, in a clean copy with the smoke run's virtualenv and JIT cache."""
    ref = smoke_run[0]
    work = clean_copy(tmp_path_factory.mktemp("cores1"))
    share_environment(ref, work)  # its interpreter and JIT cache: no second compilation
    targets = [f for f in expected_outputs(work) if "/regular/" in f and "nuD~0.5" in f
               and ("nuf~0.25_Pf~0.2_" in f or "nuf~2_Pf~0.5_" in f)]
    assert len(targets) == 4
    snakemake(work, "--cores", "1", *targets, *SMOKE)  # targets first: --configfile takes every name after it
    files = targets + ["results/homeostasis/regular/seed~1.h5", "results/injured/regular/seed~1.h5"]
    assert data_differences(ref, work, files) == []


def test_numba_threads_1_and_2_give_identical_results(small, tmp_path):
    """The same reconstruction in two processes with NUMBA_NUM_THREADS=1 and 2: the provenance
    records each thread count (so the variable really reached numba), and every dataset and every
    other attribute is identical."""
    outs = {}
    for n in (1, 2):
        outs[n] = tmp_path / f"threads{n}.h5"
        rc, _, err = run_cli("reconstruct", small["inj"], *REC, *SMALL, "-o", outs[n],
                             extra_env={"NUMBA_NUM_THREADS": str(n)})
        assert rc == 0, err
    prov = {n: io.read_run(outs[n]).provenance for n in outs}
    assert (prov[1]["numba_threads"], prov[2]["numba_threads"]) == (1, 2)
    diffs = h5_differences(outs[1], outs[2])
    # the provenance differs only by the output path in the command line
    assert diffs == ["/@provenance"], diffs
    strip = [{k: v for k, v in p.items() if k not in ("created", "numba_threads", "command")} for p in prov.values()]
    assert strip[0] == strip[1]
    same = [[a for a in prov[n]["command"] if "threads" not in a] for n in (1, 2)]
    assert same[0] == same[1]
