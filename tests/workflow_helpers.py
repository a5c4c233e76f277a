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


def _is_venv_dir(entry: str) -> bool:
    return (Path(entry).parent / "pyvenv.cfg").is_file()


def user_path() -> str:
    """The caller's PATH without any virtualenv's bin/ (a new user's shell: nothing of ours on it)."""
    return os.pathsep.join(e for e in os.environ.get("PATH", "/usr/bin:/bin").split(os.pathsep)
                           if e and not _is_venv_dir(e))


def env(**extra):
    """The environment of a workflow or CLI run as a user has it: no virtualenv on PATH or
    activated (programs are called by their full path, e.g. ``SNAKEMAKE``), no display."""
    drop = ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME", "MAKEFLAGS", "MAKELEVEL", "MFLAGS", "MAKEOVERRIDES")
    out = {k: v for k, v in os.environ.items() if k not in drop}
    out["PATH"] = user_path()
    out["MPLBACKEND"] = "Agg"
    out.update(extra)
    return out


_env = env  # the name test_workflow.py used


def snakemake_exe(workdir) -> str:
    """The copy's own ``.venv/bin/snakemake`` when it has one (made by ``make figures``), else this
    interpreter's."""
    own = Path(workdir) / ".venv" / "bin" / "snakemake"
    return str(own) if own.is_file() else SNAKEMAKE


def snakemake(workdir, *args, check=True, timeout=900, exe=None):
    """``snakemake ARGS`` in workdir: the copy's own ``.venv/bin/snakemake`` when it has one (made by
    ``make figures``), else this interpreter's; ``exe`` picks another."""
    proc = subprocess.run([exe or snakemake_exe(workdir), *args], cwd=workdir, env=env(), capture_output=True,
                          text=True, timeout=timeout)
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


def share_environment(src_work: Path, dest_work: Path) -> None:
    """Give ``dest_work`` the virtualenv of ``src_work`` (a link; ``make figures`` built it there) and a
    copy of its JIT cache. The copy's jobs then run the same interpreter and package files (that
    virtualenv's editable install points at ``src_work``'s sources), so they find the kernels compiled
    for those files instead of compiling again: numba keys its cache by the source file's path, and a
    cache copied alone, used by another virtualenv, misses (about 50 s of compilation)."""
    (Path(dest_work) / ".venv").symlink_to(Path(src_work) / ".venv", target_is_directory=True)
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


def run_logged(cmd, cwd, log: Path, timeout=1800, **env_extra):
    """Run ``cmd`` in cwd with the user environment :func:`env`, output to ``log``; raise with
    the log's tail on failure. Returns seconds taken."""
    t0 = time.monotonic()
    with open(log, "w") as fh:
        proc = subprocess.run(cmd, cwd=cwd, env=env(**env_extra), stdout=fh, stderr=subprocess.STDOUT,
                              timeout=timeout)
    elapsed = time.monotonic() - t0
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} failed ({proc.returncode}) after {elapsed:.0f} s:\n"
                             f"{log.read_text(errors='replace')[-8000:]}")
    return elapsed


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """The README's first command, literally, on the smoke config: ``make figures
    CONFIG=config/smoke.yaml`` in a clean copy (what a fresh clone holds), with a PATH that holds no
    virtualenv; it builds the copy's own .venv from pyproject.toml, runs ``snakemake --cores 2`` with
    a cold numba cache, and writes the report. Returns (workdir, seconds of the workflow, log text);
    the venv build's time is left out of the seconds (it is in ``make_figures_seconds.txt``)."""
    work = clean_copy(tmp_path_factory.mktemp("smoke"))
    log = work / "make_figures.log"
    total = run_logged(["make", "figures", "CONFIG=config/smoke.yaml"], work, log,
                       NUMBA_CACHE_DIR=str(work / ".numba_cache"))
    text = log.read_text(errors="replace")
    m = re.search(r"Elapsed time: (?:(\d+):)?(\d+):(\d+(?:\.\d+)?)", text)  # the first, of the workflow
    elapsed = (int(m.group(1) or 0) * 3600 + int(m.group(2)) * 60 + float(m.group(3))) if m else total
    (work / "smoke_elapsed.txt").write_text(f"{elapsed:.1f}\n")
    (work / "make_figures_seconds.txt").write_text(f"{total:.1f}\n")
    return work, elapsed, text
