"""Run diagnostics (issue 14): band time series, the nu_a(X) maps, the diagnose command, and the new
Params options (density smoothing for nu_a, seeded homeostasis start) on small hand-made states."""

import json

import numpy as np
import pytest

from ecmfate import cli, diagnostics, fields, io, protocols
from ecmfate.params import Params
from ecmfate.state import Tissue

L = 12.0


@pytest.fixture
def p():
    return Params(domain_area=L * L, n_fibers=20, N_omega=144, n_cells_target=6, t_homeostasis=0.1,
                  t_reconstruction=0.1, snapshot_every=0.0)


def hand_made(p):
    """Three cells in the wound (|x| <= 3), one outside; a linked crossing pair in the wound, an
    unlinked crossing pair outside, one lone fibre; two signals in the wound, one outside."""
    X = [[0.0, 0.0], [2.5, 3.0], [-2.9, -4.0], [5.0, 0.0]]
    Y = [[0.0, 1.0], [0.0, 1.0], [5.0, -3.0], [5.0, -3.0], [-5.0, 5.0]]
    theta = [0.0, np.pi / 2 - 1e-3, 0.3, -1.2, 0.0]
    t = Tissue(box_length=L, X=np.array(X), R=np.full(4, 0.3), eta=np.zeros(4), Y=np.array(Y),
               theta=np.array(theta), is_new=np.zeros(5, bool), W_cell=np.full(5, p.W0),
               Z=np.array([[1.0, 1.0], [-1.0, 2.0], [4.5, 4.5]]))
    t.add_links(np.array([[0, 1]]), np.array([[0.0, 0.0]]))
    return t


def test_band_row_counts_and_link_fraction(p):
    t = hand_made(p)
    r = diagnostics.band_row(t, None, p)
    assert set(r) == set(diagnostics.DIAGNOSTIC_COLUMNS)
    assert (r["wound_n_cells"], r["intact_n_cells"]) == (3, 1)
    assert (r["wound_n_fibers"], r["intact_n_fibers"]) == (2, 3)
    assert (r["wound_n_links"], r["intact_n_links"]) == (1, 0)
    assert (r["wound_n_signals"], r["intact_n_signals"]) == (2, 1)
    # the wound's only crossing pair is linked; the intact one crosses unlinked
    assert r["wound_link_fraction"] == 1.0 and r["intact_link_fraction"] == 0.0


def test_band_row_gating_factors_are_node_means(p):
    t = hand_made(p)
    f = fields.compute_fields(t, p)
    r = diagnostics.band_row(t, f, p)
    f = fields.cell_fields(f, p)  # the fields nu_a(X) reads (smoothed over density_smoothing_length)
    f_l, f_R, f_rho = fields.nu_a_factors(f.rho, f.rho_l, f.rho_R, p)
    x = f.node_coordinates()
    wound = np.abs(x)[:, None].repeat(len(x), 1) <= L / 4  # [i, j] -> x_i
    for name, grid in (("psi_rho_l", f_l), ("psi_rho_R", f_R), ("psi_rho", f_rho)):
        assert r[f"wound_{name}"] == pytest.approx(grid[wound].mean())
        assert r[f"intact_{name}"] == pytest.approx(grid[~wound].mean())
    nu = fields.nu_a_values(f.rho, f.rho_l, f.rho_R, p)
    assert r["wound_nu_a"] == pytest.approx(nu[wound].mean())
    # signals block insemination where they sit
    assert r["wound_psi_rho_R"] < 1 and r["intact_psi_rho_R"] < 1


def test_nu_a_factors_multiply_to_nu_a(p):
    rng = np.random.default_rng(1)
    rho, rho_l, rho_R = rng.random((3, 50))
    a, b, c = fields.nu_a_factors(rho, rho_l, rho_R, p)
    assert np.allclose(p.nu_a * a * b * c, fields.nu_a_values(rho, rho_l, rho_R, p))


def test_gaussian_smoothing_matches_reference_and_keeps_mass():
    g = np.random.default_rng(0).random((12, 12))
    for ls in (1.5, 3.0):  # the twins agree once the Gaussian is resolved (l >~ 1.5 dx)
        fast = fields.gaussian_smooth(g, ls, L)
        assert np.allclose(fast, fields.gaussian_smooth_reference(g, ls, L), atol=1e-5)
        assert fast.sum() == pytest.approx(g.sum())
    assert fields.gaussian_smooth(g, 0.0, L) is not None and np.array_equal(fields.gaussian_smooth(g, 0.0, L), g)


def test_density_smoothing_only_changes_nu_a(p):
    t = hand_made(p)
    f = fields.compute_fields(t, p)
    assert p.density_smoothing_length == 2.0  # the default since model version 11
    ps, p = p, p.replace(density_smoothing_length=0.0)
    assert fields.cell_fields(f, p) is f  # off: the paper's PIC fields
    cf = fields.cell_fields(f, ps)
    assert cf.rho.max() < f.rho.max() and cf.rho.sum() == pytest.approx(f.rho.sum())
    X = np.array([[0.0, 0.0], [5.0, 5.0]])
    assert not np.allclose(fields.nu_a(f, X, ps), fields.nu_a(f, X, p))
    assert np.array_equal(fields.nu_f(f, X, ps), fields.nu_f(f, X, p))  # fibres and signals keep the PIC fields


def test_new_options_leave_todays_streams_unchanged():
    """An option added after the streams were fixed enters the key only away from the value that
    reproduces the model before it (Params.ADDED_OPTIONS), whatever today's default."""
    d = json.loads(Params(**Params.ADDED_OPTIONS).physics_json())
    assert not set(Params.ADDED_OPTIONS) & set(d)
    d11 = json.loads(Params().physics_json())  # model version 11's defaults: two of them enter
    assert d11["density_smoothing_length"] == 2.0 and d11["diamond_links"] == "P_f" and "homeostasis_start" not in d11
    # model version 5's minimiser option (model version 6): at its default the physics key is version 2-4's
    assert "solver_link_accept_factor" not in d
    assert json.loads(Params(solver_link_accept_factor=0.7).physics_json())["solver_link_accept_factor"] == 0.7
    assert json.loads(Params(homeostasis_start="seeded").physics_json())["homeostasis_start"] == "seeded"
    with pytest.raises(ValueError, match="homeostasis_start"):
        Params(homeostasis_start="grown")
    with pytest.raises(ValueError, match="density_smoothing_length"):
        Params(density_smoothing_length=-1.0)


def test_minimiser_options_leave_the_random_streams_unchanged():
    """Model version 7: the streams' key holds the minimiser's numerical options at their version
    3-6 values (tests/test_core.py pins the key itself)."""
    p = Params()
    for over in (dict(solver_residual_rtol=0.003), dict(solver_max_iter=3000, solver_lbfgs_memory=16),
                 dict(solver_kink_smoothing=0.01, solver_armijo=0.2), dict(solver_link_accept_factor=0.7),
                 dict(solver_step=2e-3, solver_theta_factor=4.0, solver_max_step=0.1, solver_projection_trigger=0.6)):
        q = Params(**over)
        assert q.physics_json() != p.physics_json()  # a trajectory may change ...
        assert q.stream_key() == p.stream_key()      # ... but not the random numbers
    assert Params(chi_l=0.2).stream_key() != p.stream_key()  # the model's parameters do enter it
    # the draws themselves: the same initial network under another tolerance, another with chi_l
    a = protocols.initial_network(p, 4)
    b = protocols.initial_network(Params(solver_residual_rtol=0.003, solver_max_step=0.1), 4)
    assert np.array_equal(a.Y, b.Y) and np.array_equal(a.theta, b.theta) and np.array_equal(a.pairs, b.pairs)
    assert not np.array_equal(protocols.initial_network(Params(chi_l=0.2), 4).Y, a.Y)


def test_the_neighbour_skin_changes_neither_the_streams_nor_the_trajectory():
    """Model version 8: the streams' key holds neighbour_skin at 0.3, since the sorted neighbour lists
    make a trajectory independent of the skin: a short homeostasis, injury and reconstruction with
    skins 0.15, 0.3 and 0.6 end in the same state, bit for bit (the lists are rebuilt at other
    times)."""
    base = dict(chi_l=0.35, nu_d=0.1, domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21,
                t_homeostasis=2.0, t_reconstruction=1.0, nu_f=2.0, P_f=0.5)
    p = Params(**base)
    ends = []
    for skin in (0.15, 0.3, 0.6):
        q = p.replace(neighbour_skin=skin)
        assert q.stream_key() == p.stream_key() and (skin == 0.3) == (q.physics_json() == p.physics_json())
        h = protocols.homeostasis(q, 3)
        pre, inj = protocols.injure(h.snapshots[-1], q)
        s = protocols.reconstruct(pre, inj, q, 3).snapshots[-1]
        ends.append((s.X, s.R, s.Y, s.theta, s.pairs, s.ell))
    assert ends[0][0].size and ends[0][4].size
    for other in (ends[0], ends[2]):
        assert all(np.array_equal(a, b) for a, b in zip(ends[1], other))


def test_seeded_start_and_time_series_columns(p):
    run = protocols.homeostasis(p.replace(homeostasis_start="seeded"), 3)
    start = run.snapshots[0]
    assert start.n_cells >= p.n_cells_target and np.all(start.R == p.R_new)
    assert protocols.homeostasis(p, 3).snapshots[0].n_cells == 0  # today's start: no cells
    net = protocols.initial_network(p, 3)
    seeded = protocols.seed_cells(net.copy(), p, 3)
    assert seeded.n_cells == p.n_cells_target and np.array_equal(seeded.Y, net.Y)
    assert np.all(np.abs(seeded.X) <= L / 2) and np.all((seeded.eta >= 0) & (seeded.eta < 1))
    ts = run.timeseries
    n = len(ts["t"])
    for c in diagnostics.DIAGNOSTIC_COLUMNS:
        assert len(ts[c]) == n, c
    assert ts["wound_n_cells"][0] + ts["intact_n_cells"][0] == ts["n_cells"][0]
    assert ts["wound_n_cells"].dtype == np.int64


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("diag")
    sets = []
    for kv in ("domain_area=144", "n_fibers=60", "N_omega=144", "n_cells_target=8", "t_homeostasis=0.2",
               "t_reconstruction=0.2", "snapshot_every=0"):
        sets += ["--set", kv]
    assert cli.main(["homeostasis", "--seed", "1", *sets, "-o", str(d / "h.h5")]) == 0
    assert cli.main(["injure", str(d / "h.h5"), "-o", str(d / "i.h5")]) == 0
    assert cli.main(["reconstruct", str(d / "i.h5"), "--nu-f", "2", "--p-f", "0.5",
                     "--nu-death", "0.5", "--seed", "1", "-o", str(d / "r.h5")]) == 0
    return d


def test_reconstruction_file_has_band_series(tiny_run):
    run = io.read_run(tiny_run / "r.h5")
    ts = run.timeseries
    assert ts["wound_n_cells"][0] == 0 and ts["wound_n_fibers"][0] == 0  # the injured tissue: an empty wound
    assert np.all(ts["wound_n_cells"] + ts["intact_n_cells"] == ts["n_cells"])
    assert np.all(ts["wound_n_signals"] + ts["intact_n_signals"] == ts["n_signals"])
    assert np.all((ts["wound_psi_rho"] >= 0) & (ts["wound_psi_rho"] <= 1))


def test_diagnose_command_writes_a_figure(tiny_run):
    out = tiny_run / "fig" / "r.png"
    assert cli.main(["diagnose", str(tiny_run / "r.h5"), "-o", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["diagnose", str(tiny_run / "r.h5"), "-o", str(tiny_run / "r.txt")]) == 2


def test_diagnose_refuses_a_file_without_diagnostics(tiny_run, capsys):
    run = io.read_run(tiny_run / "r.h5")
    old = {k: v for k, v in run.timeseries.items() if k not in diagnostics.DIAGNOSTIC_COLUMNS}
    io.write_run(tiny_run / "old.h5", run.params, run.snapshots, old)
    assert cli.main(["diagnose", str(tiny_run / "old.h5"), "-o", str(tiny_run / "old.png")]) == 2
    assert "diagnostic column" in capsys.readouterr().err
    assert not (tiny_run / "old.png").exists()


def test_nu_a_link_bound_against_a_brute_force_maximum():
    """psi(-Delta/(rho_s h_s))^2 is the maximum over rho (and rho_R = 0) of the two density factors
    of nu_a(X) when rho_l = rho + Delta; link_excess counts Delta from fibres and links."""
    from ecmfate.diagnostics import link_excess, nu_a_link_bound
    from ecmfate.fields import nu_a_factors

    p = Params()
    rho = np.linspace(0.0, 1.5, 300001)
    for delta in (-0.2, -0.05, 0.0, 0.01, 0.05, 0.17, 0.3):
        f_l, f_R, f_rho = nu_a_factors(rho, rho + delta, np.zeros_like(rho), p)
        brute = float(np.max(f_l * f_R * f_rho))
        assert nu_a_link_bound(delta, p) == pytest.approx(brute, rel=1e-6, abs=1e-300)
    # a wound of diamonds only: two links per element, Delta = n_fibers / (5 area)
    assert link_excess(400, 400, 650.0) == pytest.approx(400 / (5 * 650.0))
    assert link_excess(813, 196, 650.0) < 0  # the pre-injury wound of docs/model.md: births possible
    assert nu_a_link_bound(link_excess(900, 740, 650.0), p) < 2e-6
    with pytest.raises(ValueError, match="area"):
        link_excess(1, 1, 0.0)
