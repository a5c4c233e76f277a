import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from ecmfate.neighbours import crossing_pairs  # noqa: E402
from ecmfate.params import Params  # noqa: E402
from ecmfate.state import Tissue  # noqa: E402


@pytest.fixture
def small_params():
    """A small periodic domain (side 12) with the paper's densities."""
    return Params(domain_area=144.0, n_fibers=177, N_omega=169)


def random_tissue(params: Params, seed: int = 0, n_cells: int = 10, link_prob: float = 0.4,
                  n_signals: int = 0) -> Tissue:
    """A random tissue with agents across the periodic boundary (cells non-overlapping)."""
    rng = np.random.default_rng(seed)
    L = params.box_length
    m = params.n_fibers
    Y = rng.uniform(-L / 2, L / 2, (m, 2))
    theta = rng.uniform(-np.pi / 2, np.pi / 2, m)
    X, R = [], []
    tries = 0
    while len(X) < n_cells and tries < 10000:
        tries += 1
        x = rng.uniform(-L / 2, L / 2, 2)
        r = rng.uniform(0.2, params.R_max)
        ok = True
        for xj, rj in zip(X, R):
            d = x - xj
            d -= L * np.round(d / L)
            if np.hypot(*d) < r + rj + 1e-3:
                ok = False
                break
        if ok:
            X.append(x)
            R.append(r)
    t = Tissue(box_length=L, X=np.array(X).reshape(-1, 2), R=np.array(R), eta=rng.random(len(X)), Y=Y,
               theta=theta, is_new=rng.random(m) < 0.3, W_cell=rng.uniform(params.W0, params.W1, m),
               Z=rng.uniform(-L / 2, L / 2, (n_signals, 2)))
    pairs, s, tt = crossing_pairs(Y, theta, params.L_f, L)
    take = rng.random(len(pairs)) < link_prob
    t.add_links(pairs[take], np.stack([s[take], tt[take]], 1))
    return t


def pytest_configure(config):
    config.addinivalue_line("markers", "paper: paper-size runs outside CI; deselected unless -m names them "
                                       "(pytest -m paper)")


def pytest_collection_modifyitems(config, items):
    """Deselect (not skip) the ``paper`` tests unless a -m expression is given; under
    ``pytest -n N --dist loadgroup`` (``make test``), group the tests for the workers."""
    if not config.getoption("markexpr", ""):
        keep = [item for item in items if item.get_closest_marker("paper") is None]
        if len(keep) != len(items):
            config.hook.pytest_deselected(items=[item for item in items if item.get_closest_marker("paper")])
            items[:] = keep
    if getattr(config.option, "loadgroup", False):  # set on the workers of `--dist loadgroup` (xdist.remote)
        _group_for_workers(items)


#: the xdist group of every test that uses the session's smoke workflow run (workflow_helpers.smoke_run)
SMOKE_GROUP = "smoke_run"
#: tests that take minutes on their own (the pip-install test: a virtualenv, a cold JIT compilation and one
#: tissue's chain, about 3 min): each its own group, sent right after the smoke group, so that the other
#: worker starts it first and the short modules fill both workers' ends (sent last, it ran alone at the end)
LONG_ALONE = ("test_pip_install_then_snakemake_without_path",)


def _group_for_workers(items) -> None:
    """One worker group per test module, so that a module-scoped fixture is built once, and one group
    for every test that needs the smoke workflow run (a session fixture: it would otherwise run once per
    worker), sent first: it is the longest chain (the workflow, the kill drill, the --cores 1 rerun), and
    the other worker takes the rest of the suite beside it, starting with the LONG_ALONE tests."""
    smoke = set()
    for item in items:
        if "smoke_run" in item.fixturenames:
            smoke.add(item.nodeid)
        group = SMOKE_GROUP if item.nodeid in smoke else item.name if item.name in LONG_ALONE else item.path.name
        item.add_marker(pytest.mark.xdist_group(group))
    # stable: the smoke group first, the long tests next, then as collected
    items.sort(key=lambda item: 0 if item.nodeid in smoke else 1 if item.name in LONG_ALONE else 2)


def _make_read_only(folder) -> str | None:
    """Make ``folder`` read-only for this process: permission bits for an ordinary user, the
    immutable attribute (chattr +i) for root, whom permission bits do not stop. Returns how, or
    None when neither works here."""
    import shutil
    import subprocess

    folder.chmod(0o555)
    if not os.access(folder, os.W_OK):
        return "permissions"
    folder.chmod(0o755)
    if shutil.which("chattr") and subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0:
        return "immutable"
    return None


@pytest.fixture
def read_only_dir(tmp_path):
    """An empty folder that this process (root included) cannot write into: (path, how). Tries
    tmp_path, then a folder in the repository (chattr needs a file system that has the attribute);
    fails (never skips) when no read-only folder can be made."""
    import shutil
    import subprocess
    import tempfile
    from pathlib import Path

    made = []
    try:
        for base in (tmp_path, Path(__file__).resolve().parents[1]):
            folder = Path(tempfile.mkdtemp(prefix=".ro-drill-", dir=base))
            made.append(folder)
            how = _make_read_only(folder)
            if how:
                yield folder, how
                return
        pytest.fail("cannot make a read-only folder here (not root: chmod; root: chattr +i on ext4/xfs/btrfs)")
    finally:
        for folder in made:
            if shutil.which("chattr"):
                subprocess.run(["chattr", "-i", str(folder)], capture_output=True)
            folder.chmod(0o755)
            shutil.rmtree(folder, ignore_errors=True)


def independent_violations(tissue: Tissue, params: Params) -> tuple[float, float]:
    """(max relative cell overlap, max link error / L_f) of ``tissue`` from all pairs in NumPy,
    independent of the mechanics kernels: (R_i + R_j - |X_i - X_j|)^+ / (R_i + R_j) with the
    minimal image, and |Y_k + ell_k omega_k - Y_m - ell_m omega_m| / L_f per link."""
    from ecmfate.state import minimal_image

    L = tissue.box_length
    ov = 0.0
    if tissue.n_cells > 1:
        i, j = np.triu_indices(tissue.n_cells, 1)
        d = minimal_image(tissue.X[j] - tissue.X[i], L)
        s = tissue.R[i] + tissue.R[j]
        ov = float(max(0.0, np.max((s - np.hypot(d[:, 0], d[:, 1])) / s)))
    le = 0.0
    if tissue.n_links:
        k, m = tissue.pairs[:, 0], tissue.pairs[:, 1]
        om = np.stack([np.cos(tissue.theta), np.sin(tissue.theta)], 1)
        psi = minimal_image(tissue.Y[k] + tissue.ell[:, :1] * om[k] - tissue.Y[m] - tissue.ell[:, 1:] * om[m], L)
        le = float(np.max(np.hypot(psi[:, 0], psi[:, 1])) / params.L_f)
    return ov, le
