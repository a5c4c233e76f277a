"""The Snakemake workflow: config validation, the smoke run from a clean copy, rerun semantics.

The smoke run (config/smoke.yaml) takes a few minutes on 2 cores; it runs once per session in a
copy of the repository's tracked files, and the rerun checks are dry runs on that copy.
"""

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SNAKEMAKE = str(BIN / "snakemake")


def _env():
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["MPLBACKEND"] = "Agg"
    return env


def snakemake(workdir, *args, check=True, timeout=900):
    proc = subprocess.run([SNAKEMAKE, *args], cwd=workdir, env=_env(), capture_output=True, text=True,
                          timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"snakemake {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n"
                             f"{proc.stderr[-6000:]}")
    return proc


def clean_copy(dest: Path) -> Path:
    """Copy what a clean clone holds (tracked files and untracked, non-ignored ones)."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def planned_jobs(workdir, *args) -> dict[str, int]:
    """Rule -> job count of a dry run."""
    out = snakemake(workdir, "-n", "--cores", "2", *args).stdout
    counts = {}
    m = re.search(r"Job stats:\n(.*?)\n\n", out, re.S)
    if not m:
        return counts
    for line in m.group(1).splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit() and parts[0] != "total":
            counts[parts[0]] = int(parts[1])
    return counts


SMOKE = ("--configfile", "config/smoke.yaml")


def expected_outputs(workdir):
    """Every target the smoke config should produce."""
    names = ["fig1_model", "fig3_regular", "fig4_dynamic", "fig5_upsilon_regular", "fig6_upsilon_moderate",
             "fig7_upsilon_dynamic", "fig8_upsilon_nuD1", "figA1_potential", "figA2_pic", "figA3_psi",
             "phase_upsilon"]
    files = [f"results/figures/{n}.{e}" for n in names for e in ("pdf", "png")]
    files += [f"results/videos/S{i}.mp4" for i in range(1, 5)]
    files += ["results/tables/upsilon.csv", "results/tables/table1_parameters.csv",
              "results/tables/table1_parameters.md"]
    for t in ("regular", "moderate", "dynamic"):
        files.append(f"results/homeostasis/{t}/seed~1.h5")
        for a in ("0.25", "2"):
            for b in ("0.2", "0.5"):
                for c in ("0.5", "1"):
                    files.append(f"results/reconstruction/{t}/nuf~{a}_Pf~{b}_nuD~{c}/seed~1.h5")
                    files.append(f"results/quantifiers/{t}/nuf~{a}_Pf~{b}_nuD~{c}/seed~1.csv")
    return files


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    work = clean_copy(tmp_path_factory.mktemp("smoke"))
    t0 = time.monotonic()
    proc = snakemake(work, "--cores", "2", *SMOKE)
    elapsed = time.monotonic() - t0
    (work / "smoke_elapsed.txt").write_text(f"{elapsed:.1f}\n")
    return work, elapsed, proc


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
    assert "fig_appendix" not in jobs and "table1" not in jobs
    assert jobs.get("upsilon_table") == 1 and jobs.get("fig_upsilon") == 4


@pytest.mark.slow
def test_rerun_plot_edit_reruns_only_figures(smoke_run):
    work, _, _ = smoke_run
    module = work / "src/ecmfate/plotting/upsilon.py"
    old = module.stat().st_mtime
    os.utime(module, (old + 10, old + 10))
    try:
        jobs = planned_jobs(work, *SMOKE)
    finally:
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
