"""The Snakemake workflow: config validation, the smoke run from a clean copy, rerun semantics.

The smoke run (config/smoke.yaml) takes a few minutes on 2 cores; it runs once per session in a
copy of the repository's tracked files, and the rerun checks are dry runs on that copy.
"""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pandas as pd
import pytest

pytest.register_assert_rewrite("workflow_helpers")
from workflow_helpers import (  # noqa: E402
    ROOT,
    SMOKE,
    clean_copy,
    env,
    expected_outputs,
    planned_jobs,
    run_logged,
    snakemake,
)

pytest_plugins = ["workflow_helpers"]  # the session fixture smoke_run, shared with test_reliability.py


# ------------------------------------------------------------------ fast checks
def test_make_test_groups_the_smoke_runs_users_on_one_worker_and_keeps_modules_whole():
    """`make test` runs on two xdist workers (--dist loadgroup): every test that needs the session's
    smoke run must share one group (else each worker runs the whole smoke workflow), sent first; the
    LONG_ALONE tests next, each in a group of its own; every other test's group is its module (a
    module-scoped fixture is built once)."""
    from conftest import LONG_ALONE, SMOKE_GROUP, _group_for_workers

    class Item:
        def __init__(self, module, name, fixtures):
            self.path, self.nodeid, self.fixturenames = Path(module), f"{module}::{name}", fixtures
            self.name = name
            self.marks = []

        def add_marker(self, mark):
            self.marks.append(mark)

    long = LONG_ALONE[0]
    items = [Item("tests/test_a.py", "t1", ["tmp_path"]), Item("tests/test_a.py", "t2", ["kill_drill", "smoke_run"]),
             Item("tests/test_b.py", "t3", []), Item("tests/test_c.py", long, ["tmp_path"]),
             Item("tests/test_c.py", "t4", ["smoke_run"]), Item("tests/test_b.py", "t5", ["monkeypatch"])]
    _group_for_workers(items)
    groups = [(it.nodeid.split("::")[1], *[m.args[0] for m in it.marks if m.name == "xdist_group"]) for it in items]
    assert groups == [("t2", SMOKE_GROUP), ("t4", SMOKE_GROUP), (long, long), ("t1", "test_a.py"),
                      ("t3", "test_b.py"), ("t5", "test_b.py")]
    assert set(LONG_ALONE) <= set(globals())  # a renamed long test would silently lose its place
    make = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    assert "--dist loadgroup --no-loadscope-reorder" in make  # the order above is the order the workers get


def test_lint_passes():
    proc = snakemake(ROOT, "--lint", check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_paper_config_dag():
    jobs = planned_jobs(ROOT, "--forceall")
    assert jobs["reconstruct"] == 3 * 3 * 6 * 2 * 3
    assert jobs["homeostasis"] == 3 * 3 and jobs["injure"] == 9
    # each reconstruction job also writes its quantifiers; the videos reuse the grid runs' files
    assert "quantify" not in jobs and "reconstruct_video" not in jobs
    assert jobs["upsilon_table"] == 1 and jobs["warm_numba_cache"] == 1
    assert jobs["fig_snapshots"] == 2 and jobs["fig_upsilon"] == 4 and jobs["fig_appendix"] == 3
    assert jobs["video"] == 4


def test_quick_config_is_the_paper_config_with_one_seed():
    """config/quick.yaml (the README's quick look) is config/config.yaml with seeds [1]: the same
    grid, figures and model, so its runs are the full study's seed-1 runs."""
    import yaml

    paper = yaml.safe_load((ROOT / "config" / "config.yaml").read_text())
    quick = yaml.safe_load((ROOT / "config" / "quick.yaml").read_text())
    assert quick.pop("seeds") == [1] and paper.pop("seeds") == [1, 2, 3]
    assert quick == paper
    jobs = planned_jobs(ROOT, "--configfile", "config/quick.yaml", "--forceall")
    assert jobs["reconstruct"] == 3 * 3 * 6 * 2 and jobs["homeostasis"] == 3


def test_video_runs_are_grid_runs_with_more_snapshots():
    """A video's grid point keeps a snapshot every video_snapshot_every t_ref (an output-only
    setting), the other grid points do not; no extra simulation runs for the videos."""
    out = snakemake(ROOT, "-n", "-p", "--cores", "2", "--forceall").stdout
    cmds = [c for c in re.findall(r"^.* -m ecmfate reconstruct .*$", out, re.M)]
    assert len(cmds) == 324
    video = [c for c in cmds if "--set snapshot_every=1" in c]
    assert len(video) == 4
    assert any("nuf~0.25_Pf~0.2_nuD~0.5/seed~1.h5" in c and "regular" in c for c in video)


def test_readme_figure_list_matches_rules():
    readme = (ROOT / "README.md").read_text()
    block = readme.split("<!-- figure-list")[1].split("<!-- end figure-list -->")[0]
    listed = set(re.findall(r"`results/figures/([A-Za-z0-9_]+)`", block))
    out = snakemake(ROOT, "-n", "--cores", "2", "--forceall").stdout
    planned = set(re.findall(r"results/figures/([A-Za-z0-9_]+)\.png", out))
    assert planned and listed == planned


# ------------------------------------------------------------------- smoke run
@pytest.mark.slow
def test_smoke_workflow_produces_every_output(smoke_run):
    work, elapsed, _ = smoke_run
    missing = [f for f in expected_outputs(work) if not (work / f).is_file() or (work / f).stat().st_size == 0]
    assert not missing, missing
    for f in expected_outputs(work):
        p = work / f
        if p.suffix == ".h5":
            with h5py.File(p) as h:
                assert h.attrs["format"] == "ecmfate-tissue/1" and len(h["snapshots"]) >= 1
        elif p.suffix == ".csv":
            assert len(pd.read_csv(p)) > 0
        elif p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        elif p.suffix == ".pdf":
            assert p.read_bytes()[:5] == b"%PDF-"
    # a crawl guard, not a timing claim (those are in docs/performance.md): 264 s on a quiet 2-core machine
    # at model version 11 and 386 s with simulations beside it, so the old bound of 300 s failed on a
    # loaded machine; a crawling minimiser (the forced-grid chain: 10-220 s per step) is far beyond 900
    assert elapsed < 900, f"smoke workflow took {elapsed:.0f} s (about 260 s on a quiet 2-core machine)"
    # every reconstruction's quantifier CSV has the rows of every snapshot of its HDF5 file, both regions
    rec = work / "results/reconstruction/regular/nuf~2_Pf~0.5_nuD~0.5/seed~1.h5"
    with h5py.File(rec) as h:
        n_snap = len(h["snapshots"])
    q = pd.read_csv(work / "results/quantifiers/regular/nuf~2_Pf~0.5_nuD~0.5/seed~1.csv")
    assert len(q) == 2 * n_snap and set(q.region) == {"wound", "domain"}
    # every simulation log shows progress lines (simulated time and ETA)
    log = (work / "logs/reconstruction/regular/nuf~2_Pf~0.5_nuD~0.5/seed~1.log").read_text()
    assert "t_ref" in log and "finished" in log
    table = pd.read_csv(work / "results/tables/upsilon.csv")
    assert set(table.region) == {"wound", "domain"} and len(table) == 2 * 24
    assert table.upsilon.notna().all()


@pytest.mark.slow
def test_readme_make_figures_needs_nothing_on_path(smoke_run):
    """`make figures` (the README's first command) ran in a clean copy with no virtualenv on PATH:
    it built the copy's own .venv from pyproject.toml and every rule found the package."""
    work, _, log = smoke_run
    assert (work / ".venv/bin/python").is_file()
    assert "command not found" not in log and "No module named" not in log
    # the environment it ran in had no virtualenv on PATH (what a new user's shell has)
    assert not [e for e in env()["PATH"].split(os.pathsep) if e and (Path(e).parent / "pyvenv.cfg").is_file()]
    assert "VIRTUAL_ENV" not in env()


@pytest.mark.slow
def test_smoke_report(smoke_run):
    """`make figures` also wrote the HTML report (`snakemake --report`) with every figure and caption."""
    work, _, _ = smoke_run
    html = (work / "results/report.html").read_text(errors="replace")
    assert len(html) > 100_000
    for name in ("fig1_model", "fig3_regular", "fig5_upsilon_regular", "fig8_upsilon_nuD1", "figA3_psi",
                 "phase_upsilon", "table1_parameters", "S1.mp4"):
        assert name in html, name
    # its front page says what this run's claims table found, from that table (not a number typed in)
    verdicts = pd.read_csv(work / "results/tables/claims.csv")["verdict"].value_counts()
    assert f"In this run: {verdicts.get('holds', 0)} of the paper's {verdicts.sum()} tested claims" in html
    assert "A rebuilt figure is not a reproduced finding" in html


@pytest.mark.slow
def test_rerun_nothing_to_do(smoke_run):
    work, _, _ = smoke_run
    assert planned_jobs(work, *SMOKE) == {}


@pytest.mark.slow
def test_rerun_new_grid_point_runs_only_new_simulations(smoke_run):
    work, _, _ = smoke_run
    extra = work / "extra.yaml"
    extra.write_text("grid:\n  tissue: [regular, moderate, dynamic]\n  nu_f: [0.25, 2]\n"
                     "  P_f: [0.2, 0.5, 0.3]\n  nu_D: [0.5, 1]\n")
    jobs = planned_jobs(work, *SMOKE, "extra.yaml")
    assert jobs.get("reconstruct") == 3 * 2 * 2
    assert "homeostasis" not in jobs and "injure" not in jobs and "warm_numba_cache" not in jobs
    assert "video" not in jobs and "fig_snapshots" not in jobs
    assert "fig_appendix" not in jobs
    # Table 1 lists the grid values, so it is one of the aggregates that a new grid point updates
    assert jobs.get("table1", 1) == 1
    assert jobs.get("upsilon_table") == 1 and jobs.get("fig_upsilon") == 4


@pytest.mark.slow
def test_rerun_plot_edit_reruns_only_figures(smoke_run):
    work, _, _ = smoke_run
    module = work / "src/ecmfate/plotting/upsilon.py"
    text, old = module.read_text(), module.stat().st_mtime
    # a real edit: Snakemake ignores a newer mtime when the content checksum is unchanged
    module.write_text(text + "\n# an edit of the plotting module\n")
    now = time.time() + 10  # newer than every output (copy2 kept the source's old mtime)
    os.utime(module, (now, now))
    try:
        jobs = planned_jobs(work, *SMOKE)
    finally:
        module.write_text(text)
        os.utime(module, (old, old))
    assert set(jobs) == {"fig_upsilon", "fig_phase_upsilon"}, jobs


@pytest.mark.slow
def test_rerun_model_parameter_reruns_dependants(smoke_run):
    work, _, _ = smoke_run
    # a quantifier setting reruns the reconstruction jobs (they write the quantifiers), never the homeostasis
    (work / "quant.yaml").write_text("model:\n  E0: 0.5\n")
    jobs = planned_jobs(work, *SMOKE, "quant.yaml")
    assert "homeostasis" not in jobs and "injure" not in jobs
    assert jobs.get("reconstruct") == 24 and jobs.get("upsilon_table") == 1
    (work / "rec.yaml").write_text("model:\n  nu_R: 10.0\n")
    jobs = planned_jobs(work, *SMOKE, "rec.yaml")
    assert "homeostasis" not in jobs and jobs.get("reconstruct") == 24 and jobs.get("video") == 4
    (work / "hom.yaml").write_text("model:\n  c1: 4.0\n")
    jobs = planned_jobs(work, *SMOKE, "hom.yaml")
    assert jobs.get("homeostasis") == 3 and jobs.get("reconstruct") == 24


@pytest.mark.slow
def test_study_floor_benchmark_on_the_smoke_run(smoke_run, monkeypatch):
    """benchmarks/study_floor.py (docs/performance.md, "A floor under the study's time") on the smoke
    run's jobs: each job's iterations are its recorded relax iterations scaled up by about record_every, and
    its floors (one gradient, then gradient and residual, per iteration) stay below its measured time."""
    work, _, _ = smoke_run
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import study_floor

    from ecmfate import io

    d = study_floor.study_rows(work, 2, 5)  # the fastest of 5 calls: the two floors' order is not timing noise
    assert len(d) == 24 and d.measured_s.notna().all()
    for row in d.itertuples():
        path = work / "results/reconstruction" / row.tissue / row.point / f"{row.seed}.h5"
        with h5py.File(path) as h:
            recorded = float(h["timeseries/relax_iterations"][1:].sum())
        every = io.read_params(path).record_every
        # one row in every record_every steps, and one at each snapshot time besides
        assert every * recorded / 2 <= row.iterations <= every * recorded, row
        assert 0 < row.floor_gradient_s < row.floor_residual_s < row.measured_s, row
    text = study_floor.report(d, 2)
    assert "floor, one gradient per iteration" in text and "24 of 24 jobs have one" in text


@pytest.mark.slow
def test_iteration_profile_timers_on_the_smoke_run(smoke_run):
    """benchmarks/iteration_profile.py --timers (docs/performance.md, "Where an iteration's time goes")
    on a smoke injured tissue: every relax and every call into a kernel within it timed, the kernels a
    share of the relaxes between 0 and 100 %."""
    work, _, _ = smoke_run
    injured = work / "results/injured/regular/seed~1.h5"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks/iteration_profile.py"), str(injured), "--t", "0.5",
                           "--timers"], capture_output=True, text=True, timeout=300, cwd=work)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = re.search(r"relax: 10 calls, .* (\d+) iterations, .*\nkernels: .*\(([\d.]+) %\).*relax / kernels = ([\d.]+)",
                  proc.stdout)
    assert m, proc.stdout
    assert int(m.group(1)) >= 10 and 0 < float(m.group(2)) < 100 and float(m.group(3)) > 1, proc.stdout
    assert "mechanics.energy._energy_grad_kernel" in proc.stdout


# What the installed-package run builds: one tissue's chain (the regular one, the cheapest) and every
# kind of rule on it: homeostasis, injury, reconstruction with its quantifiers, a Upsilon figure, a
# snapshot figure, the model figure, a video, an appendix figure and Table 1. The whole smoke
# workflow already runs in `smoke_run` (from the README's command) and again in the kill drill; a third
# full run here cost about 4 minutes of the suite's time and checked nothing more about the install.
PIP_TARGETS = ["results/figures/fig5_upsilon_regular.png", "results/figures/fig3_regular.png",
               "results/figures/fig1_model.png", "results/videos/S1.mp4", "results/figures/figA1_potential.png",
               "results/tables/table1_parameters.csv"]


@pytest.mark.slow
def test_pip_install_then_snakemake_without_path(tmp_path):
    """`pip install .` (not editable) into a new virtualenv, then that venv's bin/snakemake on the
    smoke config, from a clean copy with no virtualenv on PATH: every kind of rule runs the installed
    package (:data:`PIP_TARGETS`: the regular tissue's chain and a figure of each kind)."""
    work = clean_copy(tmp_path / "work")
    venv = tmp_path / "venv"
    run_logged(["python3", "-m", "venv", str(venv)], tmp_path,
               tmp_path / "venv.log")
    run_logged([str(venv / "bin/python"), "-m", "pip", "install", "--quiet", "."], work, tmp_path / "pip.log")
    snake = venv / "bin/snakemake"
    run_logged([str(snake), "--cores", "2", *PIP_TARGETS, *SMOKE], work, tmp_path / "snakemake.log",
               NUMBA_CACHE_DIR=str(work / ".numba_cache"))  # targets first: --configfile takes every name after it
    chain = [f for f in expected_outputs(work) if "/regular/" in f and "nuD~0.5" in f]
    assert len(chain) == 8  # 4 reconstructions and their quantifiers
    expected = [*PIP_TARGETS, *chain, "results/homeostasis/regular/seed~1.h5", "results/injured/regular/seed~1.h5"]
    missing = [f for f in expected if not (work / f).is_file()]
    assert not missing, missing
    # only the regular tissue ran: the targets did not pull in the rest of the grid
    assert not (work / "results/homeostasis/dynamic").exists()
    # the jobs ran the installed copy of the package, not this checkout's sources
    log = (tmp_path / "snakemake.log").read_text()
    assert "command not found" not in log
    import_check = subprocess.run([str(venv / "bin/python"), "-c", "import ecmfate; print(ecmfate.__file__)"],
                                  capture_output=True, text=True, env=env(), cwd=tmp_path, check=True).stdout
    assert str(venv) in import_check
