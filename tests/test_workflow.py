"""The Snakemake workflow: config validation, the smoke run from a clean copy, rerun semantics.

The smoke run (config/smoke.yaml) takes a few minutes on 2 cores; it runs once per session in a
copy of the repository's tracked files, and the rerun checks are dry runs on that copy.
"""

import os
import re
import time

import h5py
import pandas as pd
import pytest

pytest.register_assert_rewrite("workflow_helpers")
from workflow_helpers import ROOT, SMOKE, expected_outputs, planned_jobs, snakemake  # noqa: E402

pytest_plugins = ["workflow_helpers"]  # the session fixture smoke_run, shared with test_reliability.py


# ------------------------------------------------------------------ fast checks
def test_lint_passes():
    proc = snakemake(ROOT, "--lint", check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_paper_config_dag():
    jobs = planned_jobs(ROOT, "--forceall")
    assert jobs["reconstruct"] == 3 * 3 * 6 * 2 * 3
    assert jobs["homeostasis"] == 3 * 3 and jobs["injure"] == 9
    assert jobs["quantify"] == 324 and jobs["upsilon_table"] == 1 and jobs["warm_numba_cache"] == 1
    assert jobs["fig_snapshots"] == 2 and jobs["fig_upsilon"] == 4 and jobs["fig_appendix"] == 3
    assert jobs["video"] == 4 and jobs["reconstruct_video"] == 4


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
    assert elapsed < 300, f"smoke workflow took {elapsed:.0f} s (target: <= 300 s on 2 cores)"
    # every simulation log shows progress lines (simulated time and ETA)
    log = (work / "logs/reconstruction/regular/nuf~2_Pf~0.5_nuD~0.5/seed~1.log").read_text()
    assert "t_ref" in log and "finished" in log
    table = pd.read_csv(work / "results/tables/upsilon.csv")
    assert set(table.region) == {"wound", "domain"} and len(table) == 2 * 24
    assert table.upsilon.notna().all()


@pytest.mark.slow
def test_smoke_report(smoke_run):
    """`snakemake --report` builds the HTML report with every figure and caption."""
    work, _, _ = smoke_run
    snakemake(work, "--cores", "2", *SMOKE, "--report", "results/report.html")
    html = (work / "results/report.html").read_text(errors="replace")
    assert len(html) > 100_000
    for name in ("fig1_model", "fig3_regular", "fig5_upsilon_regular", "fig8_upsilon_nuD1", "figA3_psi",
                 "phase_upsilon", "table1_parameters", "S1.mp4"):
        assert name in html, name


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
    assert jobs.get("reconstruct") == 3 * 2 * 2 and jobs.get("quantify") == 12
    assert "homeostasis" not in jobs and "injure" not in jobs and "warm_numba_cache" not in jobs
    assert "reconstruct_video" not in jobs and "video" not in jobs and "fig_snapshots" not in jobs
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
    (work / "quant.yaml").write_text("model:\n  E0: 0.5\n")
    jobs = planned_jobs(work, *SMOKE, "quant.yaml")
    assert "reconstruct" not in jobs and "homeostasis" not in jobs
    assert jobs.get("quantify") == 24 and jobs.get("upsilon_table") == 1
    (work / "rec.yaml").write_text("model:\n  nu_R: 10.0\n")
    jobs = planned_jobs(work, *SMOKE, "rec.yaml")
    assert "homeostasis" not in jobs and jobs.get("reconstruct") == 24 and jobs.get("reconstruct_video") == 4
    (work / "hom.yaml").write_text("model:\n  c1: 4.0\n")
    jobs = planned_jobs(work, *SMOKE, "hom.yaml")
    assert jobs.get("homeostasis") == 3 and jobs.get("reconstruct") == 24
