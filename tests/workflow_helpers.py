"""Helpers shared by the workflow tests (test_workflow.py, test_reliability.py).

A pytest plugin module: test modules load it with ``pytest_plugins = ["workflow_helpers"]``, so
the session fixture ``smoke_run`` (the smoke workflow in a clean copy, a few minutes on 2
cores) runs once per session however many modules use it.
"""

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SNAKEMAKE = str(BIN / "snakemake")
SMOKE = ("--configfile", "config/smoke.yaml")


def env(**extra):
    """The environment of a workflow run: the virtualenv first on PATH, no display."""
    out = dict(os.environ)
    out["PATH"] = f"{BIN}{os.pathsep}{out.get('PATH', '')}"
    out["MPLBACKEND"] = "Agg"
    out.update(extra)
    return out


_env = env  # the name test_workflow.py used


def snakemake(workdir, *args, check=True, timeout=900):
    proc = subprocess.run([SNAKEMAKE, *args], cwd=workdir, env=env(), capture_output=True, text=True,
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


def copy_numba_cache(src_work: Path, dest_work: Path) -> None:
    """Reuse the JIT cache of another working copy (same sources: the package is installed
    editable, so every copy imports the same files); saves the warm-up compilation."""
    src = Path(src_work) / ".numba_cache"
    if src.is_dir():
        shutil.copytree(src, Path(dest_work) / ".numba_cache", dirs_exist_ok=True)


def planned_jobs(workdir, *args) -> dict[str, int]:
    """Rule -> job count of a dry run (the `all` target rule left out)."""
    out = snakemake(workdir, "-n", "--cores", "2", *args).stdout
    counts = {}
    m = re.search(r"Job stats:\n(.*?)\n\n", out, re.S)
    if not m:
        return counts
    for line in m.group(1).splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit() and parts[0] not in ("total", "all"):
            counts[parts[0]] = int(parts[1])
    return counts


def planned_outputs(workdir, *args) -> set[str]:
    """Every output file of every job a dry run plans."""
    out = snakemake(workdir, "-n", "--cores", "2", *args).stdout
    files = set()
    for m in re.finditer(r"^\s+output: (.*)$", out, re.M):
        files.update(f.strip() for f in m.group(1).split(","))
    return files


def expected_outputs(workdir=None):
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
    """The smoke workflow, uninterrupted, `--cores 2`, in a clean copy: (workdir, seconds, process)."""
    work = clean_copy(tmp_path_factory.mktemp("smoke"))
    t0 = time.monotonic()
    proc = snakemake(work, "--cores", "2", *SMOKE)
    elapsed = time.monotonic() - t0
    (work / "smoke_elapsed.txt").write_text(f"{elapsed:.1f}\n")
    return work, elapsed, proc
