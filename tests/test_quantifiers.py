"""Tests of the structural quantifiers E, N_C, A, N_E and the global error Upsilon.

Hand-built configurations; the expected values are worked out in the comments. Default box:
|Omega| = 1300, L = 36.0555, x_max = 18.0278, wound band |x| <= x_max/2 = 9.0139.
Cells of radius R = 0.5 placed 2R = 1.0 apart touch; the neighbour reach is
R_i + R_j + 0.5 max(R_i, R_j) = 1.25 for them, and the next lattice distance sqrt(3) = 1.73
(hexagonal) or 2.0 (chain) is out of reach, so only touching cells are neighbours.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest

from ecmfate import Params, Tissue
from ecmfate.neighbours import crossing_pairs
from ecmfate.quantifiers import (
    SNAPSHOT_COLUMNS,
    cell_neighbour_pairs,
    cell_neighbour_pairs_brute,
    cluster_alignment,
    connected_components,
    connected_components_brute,
    fiber_neighbour_pairs,
    fiber_neighbour_pairs_brute,
    quantify,
    quantify_regions,
    quantify_snapshots,
    region_mask,
    structures,
    upsilon,
)
from ecmfate.state import wrap_positions

P = Params()
L = P.box_length
XM = P.x_max
R0 = 0.5


# ------------------------------------------------------------------ builders
def hex_patch(cx=0.0, cy=0.0, rings=2, spacing=2 * R0):
    """Hexagonal patch of 1 + 3 rings (rings + 1) cells (19 for rings=2), touching neighbours.
    Axial coordinates (q, r) with |q|, |r|, |q + r| <= rings; position (q + r/2, r sqrt(3)/2)."""
    pts = [(q + r / 2, r * math.sqrt(3) / 2) for q in range(-rings, rings + 1) for r in range(-rings, rings + 1)
           if abs(q + r) <= rings]
    return np.array(pts) * spacing + [cx, cy]


def chain(n, x0=0.0, y0=0.0, spacing=2 * R0):
    return np.array([[x0 + i * spacing, y0] for i in range(n)])


def cells(X, R=R0, phase="homeostasis", **kw):
    X = wrap_positions(np.asarray(X, float).reshape(-1, 2), L)
    return Tissue(L, X=X, R=np.full(len(X), R), eta=np.zeros(len(X)), phase=phase, **kw)


def tissue(X=None, Y=None, theta=None, link=None, phase="homeostasis", t=0.0):
    """Tissue with cells of radius R0 at X and fibres (Y, theta); ``link`` selects crossings to link."""
    X = np.zeros((0, 2)) if X is None else wrap_positions(np.asarray(X, float).reshape(-1, 2), L)
    Y = np.zeros((0, 2)) if Y is None else wrap_positions(np.asarray(Y, float).reshape(-1, 2), L)
    theta = np.zeros(0) if theta is None else np.asarray(theta, float)
    T = Tissue(L, X=X, R=np.full(len(X), R0), eta=np.zeros(len(X)), Y=Y, theta=theta,
               W_cell=np.full(len(Y), 10.0), phase=phase, t=t)
    if link is not None and len(Y):
        cr, s, tt = crossing_pairs(Y, theta, P.L_f, L)
        sel = link(len(cr))
        T.add_links(cr[sel], np.stack([s, tt], 1)[sel])
    return T


def bundle(n, x0=0.0, y0=0.0, theta=0.0, gap=0.3):
    """n parallel fibres of angle theta stacked orthogonally every ``gap`` (gap < tau_f L_f = 0.4:
    consecutive fibres are neighbours)."""
    w_perp = np.array([-math.sin(theta), math.cos(theta)])
    Y = np.array([x0, y0]) + np.arange(n)[:, None] * gap * w_perp
    return Y, np.full(n, theta)


# -------------------------------------------------------------- cell quantifiers
def test_hexagonal_patch_of_19():
    # 19 touching cells: 7 inner (centre + first ring) have 6 neighbours; of the 12 outer ring
    # cells the 6 corners have 3 and the 6 edge cells have 4 neighbours -> R has 12 cells.
    # One cluster of 19 > 5: E = 12/19, N_C = 100 * 1/19.
    T = cells(hex_patch())
    s = structures(T, P)
    assert sorted(np.bincount(s.cell_degree)[[3, 4, 6]]) == [6, 6, 7]
    assert s.cell_degree.sum() == 2 * 42  # 42 contacts in a 19-cell hexagon
    for region in ("wound", "domain"):
        q = quantify(T, P, region)
        assert q["n_cells"] == 19
        assert q["E"] == pytest.approx(12 / 19)
        assert q["N_C"] == pytest.approx(100 / 19)


def test_two_clusters_and_isolated_cells():
    # Two hexagonal patches (19 cells, 12 boundary each) + 3 isolated cells: N = 41.
    # N_C counts the 2 clusters > 5 only: 100 * 2/41. Isolated cells have 0 neighbours (they are in
    # R) but belong to no cluster > 5, so E = (12 + 12) / (19 + 19) = 12/19.
    X = np.concatenate([hex_patch(-4, 0), hex_patch(4, 0), [[0, 6], [0, -6], [-7, 7]]])
    q = quantify(cells(X), P, "domain")
    assert q["n_cells"] == 41
    assert q["N_C"] == pytest.approx(200 / 41)
    assert q["E"] == pytest.approx(24 / 38)
    # isolated cells alone: no cluster > 5 -> N_C = 0 and E = 0 by convention
    q = quantify(cells([[0, 6], [0, -6], [-7, 7]]), P, "domain")
    assert (q["N_C"], q["E"]) == (0.0, 0.0)


def test_cluster_wrapping_across_the_periodic_boundary_is_one_cluster():
    # A hexagonal patch centred 0.3 from the corner (-x_max, -x_max): after wrapping its cells
    # sit at both ends of x and of y, yet it is one cluster with the same degrees as unwrapped.
    X = hex_patch(-XM + 0.3, -XM + 0.3)
    Xw = wrap_positions(X, L)
    assert (Xw[:, 0] > 0).any() and (Xw[:, 0] < 0).any() and (Xw[:, 1] > 0).any()
    s = structures(cells(Xw), P)
    assert s.n_cell_clusters == 1
    assert np.array_equal(s.cell_degree, structures(cells(hex_patch()), P).cell_degree)
    q = quantify(cells(Xw), P, "domain")
    assert q["E"] == pytest.approx(12 / 19)
    assert q["N_C"] == pytest.approx(100 / 19)
    # the patch lies at |x| ~ x_max, outside the wound band
    assert quantify(cells(Xw), P, "wound")["n_cells"] == 0


def test_clusters_of_exactly_5_and_6_cells():
    # Chains: end cells have 1 neighbour, middle cells 2 -> every chain cell is a boundary cell.
    # 5-chain: not counted ("more than 5"); 6-chain: counted. N = 11: N_C = 100/11, E = 6/6 = 1.
    X = np.concatenate([chain(5, -6, 3), chain(6, -6, -3)])
    q = quantify(cells(X), P, "domain")
    assert q["N_C"] == pytest.approx(100 / 11)
    assert q["E"] == pytest.approx(1.0)
    q5 = quantify(cells(chain(5)), P, "domain")
    assert (q5["N_C"], q5["E"]) == (0.0, 0.0)
    q6 = quantify(cells(chain(6)), P, "domain")
    assert q6["N_C"] == pytest.approx(100 / 6) and q6["E"] == pytest.approx(1.0)


def test_neighbour_test_is_not_squared_and_uses_max_radius():
    # R_i = 0.6, R_j = 0.2: reach = 0.8 + 0.5 * 0.6 = 1.1. At distance 1.09 neighbours, at 1.11 not.
    # (The paper's squared reach (1.1)^2 = 1.21 would wrongly accept 1.11.)
    for d, expected in ((1.09, 1), (1.11, 0)):
        pairs = cell_neighbour_pairs(np.array([[0.0, 0.0], [d, 0.0]]), np.array([0.6, 0.2]), L, 0.5)
        assert len(pairs) == expected


def test_wound_region_rule_on_a_patch_straddling_the_edge():
    # Hexagonal patch centred at x = x_max/2 - 0.01 (the wound edge). x offsets of its cells:
    # row r=0: -2,-1,0,1,2; rows r=+-1: -1.5,-0.5,0.5,1.5; rows r=+-2: -1,0,1. Offsets <= 0 are
    # in the wound: 3 + 2 + 2 + 2 + 2 = 11 cells. Inner cells (6 neighbours, counted among ALL cells)
    # in the wound: the centre and first-ring cells at offsets -1, -0.5, -0.5 -> 4. So 7 of the 11
    # in-wound cells are boundary cells: E_wound = 7/11. N_C_wound = 100 * (11/19) / 11 = 100/19
    # (the straddling cluster counts with the fraction of its members inside).
    T = cells(hex_patch(XM / 2 - 0.01, 0.0))
    q = quantify(T, P, "wound")
    assert q["n_cells"] == 11
    assert q["E"] == pytest.approx(7 / 11)
    assert q["N_C"] == pytest.approx(100 / 19)
    # add 4 isolated cells inside the wound: n = 15, N_C = 100 * (11/19) / 15, E unchanged
    X = np.concatenate([hex_patch(XM / 2 - 0.01, 0.0), [[0, 0], [0, 5], [0, -5], [-5, 0]]])
    q = quantify(cells(X), P, "wound")
    assert q["n_cells"] == 15
    assert q["N_C"] == pytest.approx(100 * 11 / 19 / 15)
    assert q["E"] == pytest.approx(7 / 11)
    qd = quantify(cells(X), P, "domain")
    assert qd["N_C"] == pytest.approx(100 / 23) and qd["E"] == pytest.approx(12 / 19)


def test_region_mask_band():
    pts = np.array([[XM / 2, 0], [-XM / 2, 3], [XM / 2 + 1e-9, 0], [-XM, 0], [0, XM - 1e-3]])
    assert region_mask(pts, L, "wound").tolist() == [True, True, False, False, True]
    assert region_mask(pts, L, "domain").all()
    with pytest.raises(ValueError):
        region_mask(pts, L, "lobule")
    with pytest.raises(ValueError):
        quantify(cells(chain(2)), P, "lobule")


# -------------------------------------------------------------- fibre quantifiers
def test_fibre_neighbour_ellipse_and_angle():
    # Ellipse of semi-minor tau_f L_f = 0.4 and semi-major sqrt(0.6^2 + 0.4^2) = 0.7211.
    def n_pairs(dy=0.0, dx=0.0, dtheta=0.0):
        Y = np.array([[0.0, 0.0], [dx, dy]])
        return len(fiber_neighbour_pairs(Y, np.array([0.0, dtheta]), P.L_f, P.tau_f, L))

    assert n_pairs(dy=0.39) == 1 and n_pairs(dy=0.41) == 0
    assert n_pairs(dx=0.72) == 1 and n_pairs(dx=0.73) == 0
    # quasi-alignment |sin(dtheta)| < sin(pi/4)
    assert n_pairs(dy=0.1, dtheta=math.radians(44)) == 1
    assert n_pairs(dy=0.1, dtheta=math.radians(46)) == 0
    # nematic: theta and theta - pi are the same direction
    assert n_pairs(dy=0.1, dtheta=-math.pi + 0.1) == 1


def test_parallel_bundle_is_one_cluster_with_A_1():
    # 8 parallel fibres stacked every 0.3 (< 0.4): consecutive ones are neighbours -> one cluster;
    # all omega equal -> lambda+ = 1 -> A = 1.
    Y, th = bundle(8, theta=0.3)
    T = tissue(Y=Y, theta=th)
    s = structures(T, P)
    assert s.n_fiber_clusters == 1
    assert quantify(T, P, "domain")["A"] == pytest.approx(1.0)


def test_two_fibres_at_30_and_60_degrees():
    # Two fibres 0.1 apart. At 30 deg they are neighbours: lambda+ = (1 + |cos 30|)/2 = 0.9330
    # (mean of exp(2i theta) over {0, 60 deg} has modulus cos 30), so A = 0.9330.
    # At 60 deg they are not: two singletons with lambda+ = 1 each -> A = 1 (as written in the paper).
    Y = np.array([[0.0, 0.0], [0.0, 0.1]])
    a30 = quantify(tissue(Y=Y, theta=[0.0, math.radians(30)]), P, "domain")["A"]
    assert a30 == pytest.approx((1 + math.cos(math.radians(30))) / 2)
    a60 = quantify(tissue(Y=Y, theta=[0.0, math.radians(60)]), P, "domain")["A"]
    assert a60 == pytest.approx(1.0)
    # option: drop clusters smaller than 2 -> no fibre left -> A = 0
    assert quantify(tissue(Y=Y, theta=[0.0, math.radians(60)]), P.replace(A_min_cluster_size=2), "domain")["A"] == 0


def test_two_crossed_bundles_at_90_degrees():
    # Bundle 1: 4 horizontal fibres at y = 0, 0.3, 0.6, 0.9 spanning x in [-0.6, 0.6].
    # Bundle 2: 4 vertical fibres at x = -0.45, -0.15, 0.15, 0.45 spanning y in [-0.15, 1.05].
    # |sin 90| = 1 >= sin 45: no neighbours across bundles -> two clusters of 4, lambda+ = 1 each,
    # A = (4 + 4)/8 = 1. Every horizontal fibre crosses every vertical one: 16 crossings.
    # Linking the first 6 crossings: link fraction 6/16 (the structures keep the 10 unlinked
    # crossings; a linked pair counts once, at its link point).
    Y1, t1 = bundle(4, 0.0, 0.0, 0.0)
    Y2 = np.array([[x, 0.45] for x in (-0.45, -0.15, 0.15, 0.45)])
    t2 = np.full(4, -math.pi / 2)
    Y, th = np.concatenate([Y1, Y2]), np.concatenate([t1, t2])
    T = tissue(Y=Y, theta=th, link=lambda n: np.arange(n) < 6)
    s = structures(T, P)
    assert s.n_fiber_clusters == 2
    assert len(s.crossing_points) == 10 and len(s.link_points) == 6
    q = quantify(T, P, "domain")
    assert q["A"] == pytest.approx(1.0)
    assert q["n_links"] == 6 and q["link_fraction"] == pytest.approx(6 / 16)
    # no crossing at all -> link fraction 0 by convention
    assert quantify(tissue(Y=Y1, theta=t1), P, "domain")["link_fraction"] == 0.0


def test_random_isotropic_set_has_A_well_below_1():
    # 1000 isotropic fibres in a 10 x 10 box (density 10): the aligned-neighbour graph percolates
    # (chains of < 45 deg steps) into one giant, isotropic cluster with lambda+ ~ 1/2, so A ~ 0.5.
    # The same positions with all fibres parallel give A = 1.
    p = Params(domain_area=100.0)
    Lb = p.box_length
    rng = np.random.default_rng(3)
    Y = rng.uniform(-Lb / 2, Lb / 2, (1000, 2))
    th = rng.uniform(-math.pi / 2, math.pi / 2, 1000)
    A = quantify(Tissue(Lb, Y=Y, theta=th), p, "domain")["A"]
    assert 0.45 < A < 0.6
    assert quantify(Tissue(Lb, Y=Y, theta=np.full(1000, 0.2)), p, "domain")["A"] == pytest.approx(1.0)


def test_fibre_cluster_straddling_the_wound_edge_keeps_its_whole_lambda():
    # The 0/30-degree pair of test_two_fibres..., centres at x = x_max/2 -+ 0.05: only the first is in
    # the wound, but A_wound uses lambda+ of the whole cluster, 0.9330 (not 1 for a lone fibre).
    Y = np.array([[XM / 2 - 0.05, 0.0], [XM / 2 + 0.05, 0.1]])
    q = quantify(tissue(Y=Y, theta=[0.0, math.radians(30)]), P, "wound")
    assert q["n_fibers"] == 1
    assert q["A"] == pytest.approx((1 + math.cos(math.radians(30))) / 2)


def test_cluster_alignment_matches_eigenvalues():
    rng = np.random.default_rng(5)
    th = rng.uniform(-2, 2, 200)
    lab = rng.integers(0, 17, 200)
    lam = cluster_alignment(th, lab, 17)
    for c in range(17):
        w = np.stack([np.cos(th[lab == c]), np.sin(th[lab == c])], 1)
        Pc = w.T @ w / len(w)
        assert lam[c] == pytest.approx(np.linalg.eigvalsh(Pc)[-1], abs=1e-12)


# -------------------------------------------------------------- N_E and Upsilon
def _in_wound_state():
    # Reference content, all in the wound (so wound = domain):
    # hexagonal patch (E = 12/19, N_C = 100/19), bundle of 4 parallel fibres (lambda+ = 1) and a
    # 0/30-degree pair far away (lambda+ = 0.9330): A = (4 + 2 * 0.9330)/6.
    Yb, tb = bundle(4, -5.0, 5.0)
    Y = np.concatenate([Yb, [[5.0, 5.0], [5.0, 5.1]]])
    th = np.concatenate([tb, [0.0, math.radians(30)]])
    return tissue(X=hex_patch(), Y=Y, theta=th, phase="homeostasis", t=40.0)


def test_upsilon_is_zero_for_the_same_tissue_mirrored_shifted_and_relabelled():
    """Upsilon compares what a tissue is, not how it is stored: the mirror image x -> -x (the wound
    band is symmetric), a periodic shift along y (the band spans every y; the clusters straddle the
    boundary y = +-y_max before or after it) and a relabelling of cells and fibres all give E, N_C,
    A, N_E and Upsilon of the original, while one cell fewer in a cluster does not."""
    rng = np.random.default_rng(5)
    X = np.concatenate([hex_patch(3.0, L / 2 - 0.5), hex_patch(-2.0, -4.0, rings=1), chain(6, -8.0, 10.0),
                        chain(4, 12.0, -3.0)])
    Yb, tb = bundle(6, 1.0, L / 2 - 0.3)
    Y = np.concatenate([Yb, rng.uniform(-L / 2, L / 2, (400, 2))])
    th = np.concatenate([tb + 0.3, rng.uniform(-0.49 * np.pi, 0.49 * np.pi, 400)])
    ref_t = tissue(X=X, Y=Y, theta=th)
    ref = quantify(ref_t, P, "wound")
    assert ref["E"] > 0 and ref["N_C"] > 0 and 0 < ref["A"] < 1 and ref["n_cells"] >= 20, ref
    flip = np.array([-1.0, 1.0])
    cp, fp = rng.permutation(len(X)), rng.permutation(len(Y))
    variants = {
        "mirrored": tissue(X=X * flip, Y=Y * flip, theta=-th),
        "shifted": tissue(X=X + [0.0, 7.3], Y=Y + [0.0, 7.3], theta=th),
        "relabelled": tissue(X=X[cp], Y=Y[fp], theta=th[fp]),
    }
    for name, T in variants.items():
        q = quantify(T, P, "wound")
        for k in ("n_cells", "n_fibers", "E", "N_C", "A"):
            assert q[k] == pytest.approx(ref[k], abs=1e-12), (name, k, q[k], ref[k])
        assert upsilon(q, ref, P) == pytest.approx(0.0, abs=1e-12), name
    # a real change: the straddling patch loses one cell
    fewer = quantify(tissue(X=X[1:], Y=Y, theta=th), P, "wound")
    assert fewer["n_cells"] == ref["n_cells"] - 1 and upsilon(fewer, ref, P) > 0.01


def test_upsilon_of_a_hand_made_scar():
    # Reference E = 0.5, A = 0.6, N_C = 5, 100 cells; scar E = 0.2, A = 0.9, N_C = 1, 30 cells
    # (N_E = 0.3). Upsilon = sqrt((-0.3/0.6)^2 + (0.3/0.2)^2 + (-4/10)^2 + (-0.7/0.2)^2)
    #                      = sqrt(0.25 + 2.25 + 0.16 + 12.25) = sqrt(14.91) = 3.86135.
    ref = {"E": 0.5, "A": 0.6, "N_C": 5.0, "n_cells": 100}
    scar = {"E": 0.2, "A": 0.9, "N_C": 1.0, "n_cells": 30}
    assert upsilon(scar, ref, P) == pytest.approx(math.sqrt(14.91))
    assert upsilon(scar, ref, P) == pytest.approx(3.861346915, abs=1e-8)
    # an explicit N_E takes precedence over the cell-count ratio
    assert upsilon({**scar, "N_E": 1.0}, ref, P) == pytest.approx(math.sqrt(0.25 + 2.25 + 0.16))


def test_upsilon_of_a_scar_state_from_snapshots():
    # Scar state, in the wound: a 6-chain (E = 1, one cluster > 5) + 2 isolated cells -> n = 8,
    # N_C = 100/8 = 12.5, N_E = 8/19; fibres: two crossed bundles (A = 1).
    ref = _in_wound_state()
    A_ref = (4 + 2 * (1 + math.cos(math.radians(30))) / 2) / 6
    Y1, t1 = bundle(4)
    Y2 = np.array([[x, 0.45] for x in (-0.45, -0.15, 0.15, 0.45)])
    scar = tissue(X=np.concatenate([chain(6, -3, 5), [[4, -4], [-4, -4]]]),
                  Y=np.concatenate([Y1, Y2]), theta=np.concatenate([t1, np.full(4, -math.pi / 2)]),
                  phase="reconstruction", t=120.0)
    expected = math.sqrt(((1 - 12 / 19) / 0.6) ** 2 + ((1 - A_ref) / 0.2) ** 2
                         + ((12.5 - 100 / 19) / 10) ** 2 + ((8 / 19 - 1) / 0.2) ** 2)
    df = quantify_snapshots([ref, scar], P)
    w = df[(df.region == "wound")].reset_index(drop=True)
    assert w.loc[0, "A"] == pytest.approx(A_ref)
    assert w.loc[1, ["E", "N_C", "A"]].tolist() == pytest.approx([1.0, 12.5, 1.0])
    assert w.loc[1, "N_E"] == pytest.approx(8 / 19)
    assert w.loc[1, "upsilon"] == pytest.approx(expected)
    assert df[df.region == "domain"]["upsilon"].iloc[1] == pytest.approx(expected)  # nothing outside


def test_empty_wound_gives_zeros_without_warnings():
    # Reference: patches and fibres inside and outside the wound. After the cut nothing is left
    # in |x| <= x_max/2: n_cells = 0, E = N_C = A = link fraction = 0, N_E = 0/19 = 0.
    Yin, tin = bundle(5, 0.0, 0.0)
    Yout, tout = bundle(5, 14.0, 0.0)
    ref = tissue(X=np.concatenate([hex_patch(0, 0), hex_patch(14, 0)]), Y=np.concatenate([Yin, Yout]),
                 theta=np.concatenate([tin, tout]), phase="homeostasis")
    cut = tissue(X=hex_patch(14, 0), Y=Yout, theta=tout, phase="injured", t=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        q = quantify(cut, P, "wound")
        assert q == {"n_cells": 0, "n_fibers": 0, "n_links": 0, "link_fraction": 0.0, "E": 0.0, "N_C": 0.0, "A": 0.0}
        df = quantify_snapshots([ref, cut], P)
        quantify(Tissue(L), P, "domain")  # nothing at all
    w = df[df.region == "wound"].reset_index(drop=True)
    assert w.loc[1, "N_E"] == 0.0
    q_ref = w.loc[0]
    expected = math.sqrt((q_ref.E / 0.6) ** 2 + (q_ref.A / 0.2) ** 2 + (q_ref.N_C / 10) ** 2 + (1 / 0.2) ** 2)
    assert w.loc[1, "upsilon"] == pytest.approx(expected)
    assert q_ref.E == pytest.approx(12 / 19) and q_ref.A == pytest.approx(1.0)
    d = df[df.region == "domain"].reset_index(drop=True)
    assert d.loc[1, "N_E"] == pytest.approx(19 / 38)


def test_quantify_snapshots_columns_and_reference_rule():
    T = _in_wound_state()
    later = T.with_phase("reconstruction", 50.0)
    df = quantify_snapshots([T, later, later], P)
    assert list(df.columns) == SNAPSHOT_COLUMNS == [
        "t", "phase", "region", "n_cells", "n_fibers", "n_links", "link_fraction", "E", "N_C", "A", "N_E", "upsilon"]
    assert df["region"].tolist() == ["wound", "domain"] * 3
    assert df["t"].tolist() == [40.0, 40.0, 50.0, 50.0, 50.0, 50.0]
    assert df["phase"].tolist()[:2] == ["homeostasis"] * 2
    assert df.loc[:1, "N_E"].tolist() == [1.0, 1.0] and df.loc[:1, "upsilon"].tolist() == [0.0, 0.0]
    assert df["N_E"].notna().all() and df["upsilon"].notna().all()
    # first snapshot not in homeostasis: no reference, N_E and upsilon NaN, written empty in CSV
    df2 = quantify_snapshots([later, T], P)
    assert df2["N_E"].isna().all() and df2["upsilon"].isna().all()
    line = df2.to_csv(index=False).splitlines()[1]
    assert line.endswith(",,")
    # rows agree with quantify
    q = quantify(T, P, "domain")
    assert df.iloc[1][list(q)].tolist() == pytest.approx(list(q.values()))
    assert quantify_regions(T, P)["wound"] == quantify(T, P, "wound")
    empty = quantify_snapshots([], P)
    assert list(empty.columns) == SNAPSHOT_COLUMNS and len(empty) == 0


# ---------------------------------------------------- kernels vs brute-force twins
def _random_cells(rng, n):
    X = rng.uniform(-L / 2, L / 2, (n, 2))
    X[: n // 5, 0] = rng.uniform(-L / 2, -L / 2 + 1.0, n // 5)  # crowd the periodic seam
    return X, rng.uniform(0.1, 0.66, n)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cell_graph_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    X, R = _random_cells(rng, 600)
    fast = cell_neighbour_pairs(X, R, L, P.eps_a_factor)
    slow = cell_neighbour_pairs_brute(X, R, L, P.eps_a_factor)
    assert len(slow) > 50
    assert np.array_equal(fast, slow[np.lexsort((slow[:, 1], slow[:, 0]))])
    lab, nc = connected_components(len(X), fast)
    lab2, nc2 = connected_components_brute(len(X), slow)
    assert nc == nc2 and np.array_equal(lab, lab2)


@pytest.mark.parametrize("seed", [0, 1])
def test_fibre_graph_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    Y = rng.uniform(-L / 2, L / 2, (1500, 2))
    Y[:300, 1] = rng.uniform(L / 2 - 0.8, L / 2, 300)
    th = rng.uniform(-math.pi / 2, math.pi / 2, 1500)
    fast = fiber_neighbour_pairs(Y, th, P.L_f, P.tau_f, L)
    slow = fiber_neighbour_pairs_brute(Y, th, P.L_f, P.tau_f, L)
    assert len(slow) > 300
    assert np.array_equal(fast, slow[np.lexsort((slow[:, 1], slow[:, 0]))])


def test_components_match_scipy_on_random_graphs():
    rng = np.random.default_rng(7)
    for n, e in ((1, 0), (50, 0), (300, 200), (300, 600), (1000, 3000)):
        pairs = rng.integers(0, n, (e, 2))
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        lab, nc = connected_components(n, pairs)
        lab2, nc2 = connected_components_brute(n, pairs)
        assert nc == nc2 and np.array_equal(lab, lab2)
    assert connected_components(0, np.zeros((0, 2), np.int64))[1] == 0


def _reference_quantify(T, p, region):
    """Slow, literal re-implementation (Python loops, BFS) of the documented rules."""
    Xw, Yw = wrap_positions(T.X, L), wrap_positions(T.Y, L)
    n, m = len(Xw), len(Yw)
    nb = [[] for _ in range(n)]
    for i in range(n):
        for j in range(n):
            if i != j:
                d = Xw[i] - Xw[j]
                d -= L * np.round(d / L)
                if np.hypot(*d) <= T.R[i] + T.R[j] + p.eps_a_factor * max(T.R[i], T.R[j]):
                    nb[i].append(j)

    def comps(adj, size):
        lab = [-1] * size
        c = 0
        for s0 in range(size):
            if lab[s0] < 0:
                stack = [s0]
                lab[s0] = c
                while stack:
                    u = stack.pop()
                    for v in adj[u]:
                        if lab[v] < 0:
                            lab[v] = c
                            stack.append(v)
                c += 1
        return np.array(lab, int), c

    lab, _ = comps(nb, n)
    inr = [abs(x[0]) <= XM / 2 or region == "domain" for x in Xw]
    members = {c: [i for i in range(n) if lab[i] == c] for c in set(lab.tolist())}
    big = [c for c, mem in members.items() if len(mem) > 5]
    num = sum(1 for c in big for i in members[c] if inr[i] and len(nb[i]) <= 5)
    den = sum(1 for c in big for i in members[c] if inr[i])
    ncell = sum(inr)
    nc = sum(sum(inr[i] for i in members[c]) / len(members[c]) for c in big)
    half, a = 0.5 * p.L_f, math.sqrt(0.25 * p.L_f**2 + (p.tau_f * p.L_f) ** 2)
    fadj = [[] for _ in range(m)]
    w = np.array([[math.cos(t), math.sin(t)] for t in T.theta])
    for k in range(m):  # fibre k against every fibre q at once (all pairs: no neighbour list)
        d = Yw[k] - Yw
        d -= L * np.round(d / L)
        dkq = np.hypot(*(d - half * w).T) + np.hypot(*(d + half * w).T) - 2 * a
        dqk = np.hypot(*(-d - half * w[k]).T) + np.hypot(*(-d + half * w[k]).T) - 2 * a
        near = (np.minimum(dkq, dqk) <= 0) & (np.abs(np.sin(T.theta[k] - T.theta)) < math.sin(math.pi / 4))
        near[k] = False
        fadj[k] = np.flatnonzero(near).tolist()
    flab, _ = comps(fadj, m)
    finr = [abs(y[0]) <= XM / 2 or region == "domain" for y in Yw]
    tot = 0.0
    for c in set(flab.tolist()):
        mem = [k for k in range(m) if flab[k] == c]
        w = np.array([[math.cos(T.theta[k]), math.sin(T.theta[k])] for k in mem])
        lam = np.linalg.eigvalsh(w.T @ w / len(mem))[-1]
        tot += lam * sum(finr[k] for k in mem)
    return {"E": num / den if den else 0.0, "N_C": 100 * nc / ncell if ncell else 0.0,
            "A": tot / sum(finr) if sum(finr) else 0.0, "n_cells": ncell, "n_fibers": sum(finr)}


@pytest.mark.parametrize("region", ["wound", "domain"])
def test_quantify_matches_slow_reference_on_random_states(region):
    rng = np.random.default_rng(11)
    # clumpy cells so that clusters > 5 exist: 25 random hexagon-ish blobs of jittered points
    X = np.concatenate([rng.normal(c, 0.9, (6, 2)) for c in rng.uniform(-L / 2, L / 2, (25, 2))])
    Y = rng.uniform(-L / 2, L / 2, (400, 2))
    th = rng.uniform(-math.pi / 2, math.pi / 2, 400)
    T = Tissue(L, X=wrap_positions(X, L), R=rng.uniform(0.3, 0.66, len(X)), Y=Y, theta=th)
    q = quantify(T, P, region)
    ref = _reference_quantify(T, P, region)
    assert ref["E"] > 0 and ref["N_C"] > 0
    for key in ("E", "N_C", "A", "n_cells", "n_fibers"):
        assert q[key] == pytest.approx(ref[key], rel=1e-12, abs=1e-12), key


def test_link_fraction_counts_region_of_the_link_point():
    # Crossed bundles centred at x = 0 (wound) and x = 14 (outside); link all crossings of the first.
    Y1, t1 = bundle(4)
    Y2 = np.array([[x, 0.45] for x in (-0.45, -0.15, 0.15, 0.45)])
    Ya = np.concatenate([Y1, Y2])
    tha = np.concatenate([t1, np.full(4, -math.pi / 2)])
    Y = np.concatenate([Ya, Ya + [14.0, 0.0]])
    th = np.concatenate([tha, tha])
    T = tissue(Y=Y, theta=th)
    cr, s, tt = crossing_pairs(T.Y, T.theta, P.L_f, L)
    first = cr[:, 0] < 8
    T.add_links(cr[first], np.stack([s, tt], 1)[first])
    qw, qd = quantify(T, P, "wound"), quantify(T, P, "domain")
    assert (qw["n_links"], qw["link_fraction"]) == (16, 1.0)
    assert (qd["n_links"], qd["link_fraction"]) == (16, 0.5)
    assert isinstance(pd.DataFrame([qw]).n_links.iloc[0], np.integer)
