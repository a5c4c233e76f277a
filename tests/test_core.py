"""Parameters, tissue state, HDF5 I/O, neighbour search and seeds."""

import json
import math

import h5py
import numpy as np
import pytest
from conftest import random_tissue

from ecmfate import io, rng
from ecmfate.neighbours import (
    cross_pairs_within,
    cross_pairs_within_brute,
    crossing_pairs,
    crossing_pairs_brute,
    pairs_within,
    pairs_within_brute,
    segment_intersections,
    segment_intersections_brute,
)
from ecmfate.params import REMOVED_OPTIONS, ParameterError, Params, RemovedOptionWarning, parameter_table
from ecmfate.state import Tissue, wrap_angles, wrap_positions


# ----------------------------------------------------------------- parameters
def test_table1_defaults():
    p = Params()
    assert (p.domain_area, p.n_fibers, p.L_f, p.d0, p.W0, p.W1, p.W_ff, p.R_max, p.R_new) == (
        1300.0, 1600, 1.2, 0.4, 10.0, 15.0, 5.0, 0.66, 0.1)
    assert (p.nu_R, p.nu_D, p.nu_a, p.N_omega, p.L_c0, p.rho_s, p.h_s) == (20.0, 0.5, 0.2, 1444, 0.6, 0.5, 0.1)
    assert math.isclose(p.box_length, math.sqrt(1300))
    assert math.isclose(p.g(0.8), 2.0)
    assert p.pic_n == 38
    assert math.isclose(p.nu_l, 0.1 / 0.9 * 1e-3)
    assert math.isclose(p.K_g * p.t_g / p.dt, p.R_max**3)


def test_counts_follow_the_domain_at_the_papers_densities():
    """n_fibers, n_cells_target and N_omega at 0 (the default) are Table 1's densities at any
    domain_area: the paper's 1600 / 190 / 1444 at 1300, and PIC boxes of the paper's size on a small
    domain (150 units: 13 x 13 boxes of side 0.942, not 38 x 38 of 0.32); a value given is kept, and
    Params.replace derives the counts again for a new area."""
    small = Params(domain_area=150.0)
    assert (small.n_fibers, small.n_cells_target, small.N_omega) == (185, 22, 169)
    assert abs(small.box_length / small.pic_n - Params().box_length / Params().pic_n) < 0.01
    assert small.derived_counts == {"n_fibers", "n_cells_target", "N_omega"}
    forced = Params(domain_area=150.0, N_omega=1444)
    assert forced.N_omega == 1444 and forced.n_fibers == 185 and forced.derived_counts == {"n_fibers",
                                                                                           "n_cells_target"}
    big = small.replace(domain_area=1300.0)
    assert (big.n_fibers, big.n_cells_target, big.N_omega) == (1600, 190, 1444)
    assert forced.replace(domain_area=1300.0).N_omega == 1444  # given, so kept
    assert Params.from_json(small.to_json()) == small


def test_unknown_values_are_marked():
    rows = {r["name"]: r for r in parameter_table()}
    for name in ("c1", "rho_g", "rho0", "rho_R_star", "d0_sph", "dt", "t_homeostasis", "W_cell_law"):
        assert rows[name]["source"] == "default" and rows[name]["reason"], name
    for name in ("R_max", "L_f", "W0", "nu_a", "domain_area"):
        assert rows[name]["source"] == "paper", name


def test_from_dict_partial_and_strings():
    p = Params.from_dict({"dt": "0.02", "n_fibers": "100", "repel_linked": "false", "snapshot_times": "1, 0.5"})
    assert p.dt == 0.02 and p.n_fibers == 100 and p.repel_linked is False and p.snapshot_times == (0.5, 1.0)
    assert p.W0 == 10.0


@pytest.mark.parametrize("bad, word", [
    ({"nu_ff": 1.0}, "nu_ff"), ({"dt": -1}, "dt"), ({"P_f": 1.5}, "P_f"), ({"n_fibers": 1.5}, "n_fibers"),
    ({"dt": "abc"}, "dt"), ({"chi_l": 1.0}, "chi_l"), ({"W_cell_law": "x"}, "W_cell_law"),
    ({"solver_link_accept_factor": 0.3}, "solver_link_accept_factor"),
    ({"solver_link_accept_factor": 1.2}, "solver_link_accept_factor"),
    ({"solver_method": "lbfgs"}, "removed parameter name.*'solver_method'"),
    ({"solver_projection_guard": False, "dt": 0.02}, "removed parameter name.*'solver_projection_guard'"),
])
def test_bad_parameters_name_the_key(bad, word):
    with pytest.raises(ParameterError, match=word):
        Params.from_dict(bad)


def test_misspelt_parameter_suggests():
    with pytest.raises(ParameterError, match="did you mean 'nu_f'"):
        Params.from_dict({"nu_ff": 1})


def test_json_round_trip():
    p = Params(dt=0.02, chi_l=0.35)
    assert Params.from_json(p.to_json()) == p


# the sha256 of Params().stream_key() and of one non-default example's, computed on 52e455a (before
# issue 29 removed 14 minimiser options): the random streams must not change
STREAM_KEY_SHA256 = "79ba8e3d05f5ce43800b0e2482b519046d6fdc01b22fc760c95175cb54b9f414"
STREAM_KEY_EXAMPLE = dict(chi_l=0.35, nu_d=0.1, domain_area=300.0, solver_residual_rtol=0.003, solver_max_iter=3000,
                          solver_lbfgs_memory=16, solver_kink_smoothing=0.01, solver_link_accept_factor=0.7,
                          solver_step=2e-3)
STREAM_KEY_EXAMPLE_SHA256 = "590e500bf954eda3ec3b3a0a7fab6441a76292deda284ce3356b78ab2043ba7a"


#: the three choices model version 11 changed, at their version 10 values
MODEL_V10 = dict(diamond_links="always", cell_population_cap="always", density_smoothing_length=0.0)


def test_stream_key_is_the_one_the_streams_were_fixed_with():
    """Params.stream_key() of model version 10's defaults and of a run that sets the minimiser's
    remaining options is the same string as before the options were removed (its sha256 on 52e455a):
    the removed names enter it at their values of STREAM_KEY_SOLVER, and "solver_method" as "lbfgs".
    So a config that sets version 10's three choices (MODEL_V10) draws version 10's random numbers;
    version 11's defaults draw others."""
    import hashlib

    from ecmfate.params import STREAM_KEY_SOLVER

    def sha(p):
        return hashlib.sha256(p.stream_key().encode()).hexdigest()

    assert sha(Params(**MODEL_V10)) == STREAM_KEY_SHA256
    assert sha(Params(**STREAM_KEY_EXAMPLE, **MODEL_V10)) == STREAM_KEY_EXAMPLE_SHA256
    assert sha(Params()) != STREAM_KEY_SHA256
    key = json.loads(Params(**STREAM_KEY_EXAMPLE).stream_key())
    assert {k: v for k, v in key.items() if k.startswith("solver_")} == {**STREAM_KEY_SOLVER, "solver_method": "lbfgs"}
    assert set(REMOVED_OPTIONS) - {"solver_residual_force_floor", "solver_projection_guard", "solver_newton_settle",
                                   "solver_hold_stalled_clusters"} <= set(key)  # the options of versions 3-6
    assert not set(REMOVED_OPTIONS) & set(Params.names())


OLD_FILE = "model_v10_homeostasis.h5"  # written on 52e455a: ecmfate homeostasis --chi-l 0.35 --nu-d 0.1 --seed 2
#                                        --set domain_area=100 --set t_homeostasis=0.3 --set snapshot_times=


def test_a_file_written_before_the_options_were_removed_is_read(capsys):
    """A file of model version 10 (52e455a) holds the 14 removed minimiser options in its params: they
    are dropped (at their former defaults, silently), every other parameter is read, and `ecmfate info`
    summarises it. A file whose run set one of them to another value is read with a warning naming it."""
    import warnings
    from pathlib import Path

    from ecmfate.cli import main

    path = Path(__file__).parent / "data" / OLD_FILE
    with h5py.File(path, "r") as f:
        raw = json.loads(f.attrs["params"])
    assert set(REMOVED_OPTIONS) <= set(raw) and all(raw[k] == v for k, v in REMOVED_OPTIONS.items())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run = io.read_run(path)
    assert run.params == Params.from_dict({k: v for k, v in raw.items() if k not in REMOVED_OPTIONS})
    assert (run.params.chi_l, run.params.nu_d, run.params.domain_area, run.params.solver_max_iter) == (0.35, 0.1, 100.0,
                                                                                                      400)
    assert len(run.snapshots) == 2 and run.snapshots[-1].n_cells == 5 and len(run.timeseries["t"]) == 3
    assert main(["info", str(path)]) == 0
    assert "2 snapshot(s)" in capsys.readouterr().out
    raw["solver_method"], raw["solver_newton_settle"] = "projected_gradient", 0.0
    with pytest.warns(RemovedOptionWarning, match=r"solver_method = 'projected_gradient'.*solver_newton_settle = 0\.0"):
        p = Params.from_json(json.dumps(raw))
    assert p == run.params


# ---------------------------------------------------------------------- state
def test_wrap_angles_flips_ell():
    p = Params(domain_area=144.0, n_fibers=150)
    t = random_tissue(p, 1)
    assert t.n_links > 5
    before = t.link_points()
    theta0, ell0 = t.theta.copy(), t.ell.copy()
    # the same geometry written with angles outside [-pi/2, pi/2): omega flips for odd k, and so must ell
    k = np.random.default_rng(0).integers(-3, 4, t.n_fibers)
    t.theta = t.theta + np.pi * k
    odd = (k % 2) != 0
    t.ell[:, 0] = np.where(odd[t.pairs[:, 0]], -t.ell[:, 0], t.ell[:, 0])
    t.ell[:, 1] = np.where(odd[t.pairs[:, 1]], -t.ell[:, 1], t.ell[:, 1])
    assert odd.any()
    t.Y = t.Y + 3 * t.box_length
    t.canonicalise()
    assert np.allclose(t.theta, theta0, atol=1e-12) and np.array_equal(t.ell, ell0)
    assert np.all(t.theta >= -np.pi / 2) and np.all(t.theta < np.pi / 2)
    assert np.all(np.abs(t.Y) <= t.box_length / 2)
    d = t.link_points() - before
    d -= t.box_length * np.round(d / t.box_length)
    assert np.abs(d).max() < 1e-9
    assert t.link_errors().max() < 1e-9


def test_wrap_helpers():
    w, f = wrap_angles(np.array([np.pi / 2, -np.pi / 2, 0.1 + np.pi, 0.1 + 2 * np.pi]))
    assert np.allclose(w, [-np.pi / 2, -np.pi / 2, 0.1, 0.1]) and list(f) == [True, False, True, False]
    P = wrap_positions(np.array([[5.0, -5.0], [-5.0, 4.999]]), 10.0)
    assert np.all(P >= -5) and np.all(P < 5)


def test_remove_fibers_reindexes_links():
    p = Params(domain_area=144.0, n_fibers=150)
    t = random_tissue(p, 2)
    pts = t.link_points()
    rm = np.zeros(t.n_fibers, bool)
    rm[::3] = True
    keep_link = ~(rm[t.pairs[:, 0]] | rm[t.pairs[:, 1]])
    t.remove_fibers(rm)
    assert t.n_fibers == 150 - rm.sum() and t.n_links == keep_link.sum()
    assert np.allclose(t.link_points(), pts[keep_link]) and t.link_errors().max() < 1e-9
    t.check_shapes()


def test_add_links_orders_pairs():
    t = Tissue(box_length=10, Y=np.zeros((3, 2)), theta=np.zeros(3))
    t.add_links([[2, 0]], [[0.1, 0.2]])
    assert t.pairs.tolist() == [[0, 2]] and t.ell.tolist() == [[0.2, 0.1]]
    with pytest.raises(ValueError):
        t.add_links([[1, 1]], [[0, 0]])


# ----------------------------------------------------------- neighbour search
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("cutoff", [0.7, 1.3, 2.9])
def test_pairs_within_vs_brute(seed, cutoff):
    rng_ = np.random.default_rng(seed)
    L = 12.0
    P = wrap_positions(rng_.uniform(-L / 2, L / 2, (300, 2)), L)
    P[:10, 0] = L / 2 - 1e-9  # agents on the periodic seam
    P = wrap_positions(P, L)
    a = {tuple(x) for x in pairs_within(P, L, cutoff)}
    b = {tuple(x) for x in pairs_within_brute(P, L, cutoff)}
    assert a == b and len(a) > 0
    Q = wrap_positions(rng_.uniform(-L / 2, L / 2, (80, 2)), L)
    c = {tuple(x) for x in cross_pairs_within(Q, P, L, cutoff)}
    d = {tuple(x) for x in cross_pairs_within_brute(Q, P, L, cutoff)}
    assert c == d


def _pairs_by_images(P, L, cutoff):
    """Independent all-pairs reference: the distance of i and j is the smallest over the 9
    periodic images of j (no rounding formula)."""
    out = set()
    shifts = [(a * L, b * L) for a in (-1, 0, 1) for b in (-1, 0, 1)]
    for i in range(len(P)):
        for j in range(i + 1, len(P)):
            d = min(math.hypot(P[j, 0] + sx - P[i, 0], P[j, 1] + sy - P[i, 1]) for sx, sy in shifts)
            if d <= cutoff:
                out.add((i, j))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_small_box_kernel_against_periodic_images(seed):
    """Cut-offs above L/3 (fewer than 3 bins) go through the numba all-pairs kernel _pairs_brute:
    compared with the 9-image distances on random states with agents on and near the seams, with
    a buffer too small at first (the recount path of _collect)."""
    from ecmfate import neighbours

    rng_ = np.random.default_rng(seed)
    L = float(rng_.uniform(3.0, 9.0))
    cutoff = float(rng_.uniform(L / 3 + 1e-6, 0.49 * L))
    P = rng_.uniform(-L / 2, L / 2, (60, 2))
    P[:6, 0] = -L / 2  # on the seam
    P[6:12, 1] = L / 2 - 1e-12
    P = wrap_positions(P, L)
    want = _pairs_by_images(P, L, cutoff)
    assert neighbours._n_bins(L, cutoff) < 3 and 0 < len(want) < 60 * 59 // 2
    got = pairs_within(P, L, cutoff)
    assert {tuple(x) for x in got} == want and len(got) == len(want)
    assert np.all(got[:, 0] < got[:, 1])
    direct = neighbours._collect(neighbours._pairs_brute, (P, L, cutoff), 0.0)  # 64 rows: recounted
    assert len(want) > 64 and {tuple(x) for x in direct} == want


def test_pairs_small_box_and_errors():
    P = np.array([[0.0, 0.0], [1.0, 0.0], [-1.9, 0.0]])
    assert {tuple(x) for x in pairs_within(P, 4.0, 1.5)} == {(0, 1), (1, 2)}  # 1 -> 2 through the seam
    assert len(pairs_within(np.zeros((0, 2)), 10.0, 1.0)) == 0
    with pytest.raises(ValueError, match="half the box"):
        pairs_within(P, 4.0, 2.5)


def test_segment_intersection_hand_case():
    # a horizontal and a vertical fibre crossing at (0.2, 0): s = 0.2 along fibre 0, t = -0.3 along fibre 1
    Y = np.array([[0.0, 0.0], [0.2, 0.3], [5.0, 5.0]])
    th = np.array([0.0, np.pi / 2 - 1e-12, 0.0])
    hit, s, t = segment_intersections(Y, th, 1.2, 20.0, np.array([[0, 1], [0, 2]]))
    assert hit.tolist() == [True, False]
    assert np.isclose(s[0], 0.2) and np.isclose(t[0], -0.3)


def test_crossings_vs_brute():
    p = Params()
    g = np.random.default_rng(3)
    L = p.box_length
    Y = g.uniform(-L / 2, L / 2, (1600, 2))
    th = g.uniform(-np.pi / 2, np.pi / 2, 1600)
    a, s, t = crossing_pairs(Y, th, p.L_f, L)
    b, s2, t2 = crossing_pairs_brute(Y, th, p.L_f, L)
    order_a, order_b = np.lexsort(a.T[::-1]), np.lexsort(b.T[::-1])
    assert np.array_equal(a[order_a], b[order_b])
    assert np.allclose(s[order_a], s2[order_b], rtol=1e-12) and np.allclose(t[order_a], t2[order_b], rtol=1e-12)
    # the paper-size network has ~1.13 crossings per fibre: (N_f - 1) 2 L_f^2 / (pi |Omega|) per fibre
    expected = 1600 * 1599 * 2 * p.L_f**2 / (np.pi * p.domain_area) / 2
    assert abs(len(a) - expected) < 4 * np.sqrt(expected)
    cand = pairs_within(Y, L, p.L_f)
    h1, s1, t1 = segment_intersections(Y, th, p.L_f, L, cand)
    h2, s2, t2 = segment_intersections_brute(Y, th, p.L_f, L, cand)
    assert np.array_equal(h1, h2) and np.allclose(s1, s2, rtol=1e-12)


# ------------------------------------------------------------------------ seeds
def test_streams_depend_only_on_seed_stage_params():
    a = rng.stream(3, "reconstruction", "x").random(4)
    assert np.array_equal(a, rng.stream(3, "reconstruction", "x").random(4))
    assert not np.array_equal(a, rng.stream(4, "reconstruction", "x").random(4))
    assert not np.array_equal(a, rng.stream(3, "reconstruction", "y").random(4))
    assert not np.array_equal(a, rng.stream(3, "homeostasis", "x").random(4))
    with pytest.raises(ValueError):
        rng.stream(-1, "x")


# -------------------------------------------------------------------------- I/O
def test_io_round_trip(tmp_path, small_params):
    t0 = random_tissue(small_params, 5, n_signals=7)
    t1 = t0.with_phase("homeostasis", t=3.5)
    ts = {"t": np.array([0.0, 3.5]), "energy": np.array([1.0, 2.0])}
    path = io.write_run(tmp_path / "a.h5", small_params, [t0, t1], ts, io.provenance(seed=11))
    run = io.read_run(path)
    assert run.params == small_params
    assert len(run.snapshots) == 2 and run.snapshots[0].identical_to(t0) and run.snapshots[1].identical_to(t1)
    assert np.array_equal(run.timeseries["energy"], ts["energy"])
    assert run.provenance["seed"] == 11 and "numba" in run.provenance and "git_commit" in run.provenance
    with h5py.File(path) as f:
        assert f.attrs["format"] == "ecmfate-tissue/1"
        assert f["snapshots/00001"].attrs["phase"] == "homeostasis"
        for key in ("cells/X", "cells/R", "fibers/Y", "fibers/theta", "fibers/is_new", "fibers/W_cell",
                    "links/pairs", "links/ell", "signals/Z"):
            assert key in f["snapshots/00000"], key
        assert f["snapshots/00000/links/pairs"].dtype == np.int64
        assert f["snapshots/00000/fibers/is_new"].dtype == bool
    last, p = io.read_snapshot(path)
    assert last.identical_to(t1) and p == small_params
    assert not list(tmp_path.glob(".*tmp"))


def test_io_partial_params_take_defaults(tmp_path, small_params):
    path = io.write_run(tmp_path / "a.h5", small_params, [random_tissue(small_params)], {})
    with h5py.File(path, "r+") as f:
        f.attrs["params"] = json.dumps({"domain_area": 144.0, "n_fibers": 177})
    # an option added after the streams were fixed, missing from the file, takes the value that
    # reproduces the model before it (the file predates it), not today's default
    assert io.read_params(path) == Params(domain_area=144.0, n_fibers=177, **Params.ADDED_OPTIONS)
    assert Params.from_json(json.dumps({"diamond_links": "P_f"})).diamond_links == "P_f"


def _corrupt(path, how):
    if how == "unknown_param":
        with h5py.File(path, "r+") as f:
            f.attrs["params"] = json.dumps({"domain_area": 144.0, "bogus": 1})
    elif how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "not_hdf5":
        path.write_text("hello\n")
    elif how == "wrong_format":
        with h5py.File(path, "r+") as f:
            f.attrs["format"] = "something-else/1"
    elif how == "newer":
        with h5py.File(path, "r+") as f:
            f.attrs["format"] = "ecmfate-tissue/2"
    elif how == "missing_group":
        with h5py.File(path, "r+") as f:
            del f["timeseries"]
    elif how == "missing_dataset":
        with h5py.File(path, "r+") as f:
            del f["snapshots/00000/fibers/theta"]


@pytest.mark.parametrize("how, msg", [
    ("unknown_param", "bogus"), ("truncated", "not a readable HDF5"), ("empty", "empty file"),
    ("not_hdf5", "not a readable HDF5"), ("wrong_format", "unknown format"), ("newer", "newer"),
    ("missing_group", "timeseries"), ("missing_dataset", "fibers/theta"),
])
def test_io_bad_files(tmp_path, small_params, how, msg):
    path = io.write_run(tmp_path / "a.h5", small_params, [random_tissue(small_params)], {})
    _corrupt(path, how)
    with pytest.raises(io.FileFormatError, match=msg):
        io.read_run(path)


def test_io_missing_file_and_unwritable(tmp_path, small_params, read_only_dir):
    with pytest.raises(io.FileFormatError, match="no such file"):
        io.read_run(tmp_path / "nope.h5")
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(OSError, match="cannot create output folder|not a directory"):
        io.check_writable(blocker / "sub" / "x.h5")
    # a real read-only folder (permission bits, or chattr +i for root): the probe cannot be created
    ro, how = read_only_dir
    reason = "Permission denied" if how == "permissions" else "Operation not permitted"
    with pytest.raises(OSError, match=f"output folder '{ro}' is not writable: {reason}"):
        io.check_writable(ro / "x.h5")
    with pytest.raises(OSError, match="not writable"):
        io.write_run(ro / "x.h5", small_params, [random_tissue(small_params)], {})
    assert list(ro.iterdir()) == []


def test_io_atomic_on_failure(tmp_path, small_params):
    class Boom(Exception):
        pass

    def snapshots():
        yield random_tissue(small_params)
        raise Boom

    with pytest.raises(Boom):
        io.write_run(tmp_path / "a.h5", small_params, snapshots(), {})
    assert list(tmp_path.iterdir()) == []


def test_docs_name_every_default():
    """The table of docs/model.md sec. 7 lists exactly the values the paper does not give (the Params
    fields of source "default"), each once."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text()
    sec7 = text[text.index("## 7. Values the paper does not give"):text.index("## 8. ")]
    rows = re.findall(r"^\| `([A-Za-z_0-9]+)` \|", sec7, flags=re.M)
    defaults = [r["name"] for r in parameter_table() if r["source"] == "default"]
    assert sorted(rows) == sorted(defaults), (sorted(set(defaults) - set(rows)), sorted(set(rows) - set(defaults)))


def test_independent_constraint_helper_agrees_with_mechanics(small_params):
    """conftest.independent_violations (all pairs, NumPy) against mechanics.constraint_violations on
    random states with overlapping cells and displaced links, across the periodic boundary."""
    from conftest import independent_violations

    from ecmfate.mechanics import constraint_violations

    rng = np.random.default_rng(3)
    for seed in range(5):
        t = random_tissue(small_params, seed=seed, n_cells=12)
        L = t.box_length
        t.X[0] = [0.5 * L - 0.05, rng.uniform(-1, 1)]  # cell 1 overlaps cell 0 across the boundary x = L/2
        t.X[1] = t.X[0] + [0.8 * (t.R[0] + t.R[1]), 0.1]
        t.X = wrap_positions(t.X + rng.normal(0.0, 0.05, t.X.shape), L)
        t.Y = t.Y + rng.normal(0.0, 0.01, t.Y.shape)  # link errors
        ov, le = independent_violations(t, small_params)
        assert ov > 1e-3 and le > 1e-4
        assert constraint_violations(t, small_params) == pytest.approx((ov, le), rel=1e-12, abs=1e-15)
