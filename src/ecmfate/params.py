"""Model parameters: one frozen dataclass whose defaults are the paper's Table 1.

Every field carries metadata ``source``:

* ``"paper"``   -- stated in Peurichard et al. (2019), Table 1 or the text;
* ``"derived"`` -- follows from the paper's numbers or equations;
* ``"default"`` -- **not given by the paper**; our documented choice (see
  ``docs/model.md``, section "Values the paper does not give"), with the reason in
  ``reason``.

Field names follow the paper's vocabulary (``nu_f``, ``P_f``, ``chi_l`` ...). Rates are
per t_ref, lengths in the paper's unit (about 45 um), areas in squared units.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

__all__ = ["Params", "ParameterError", "parameter_table", "DERIVED_COUNTS", "REMOVED_OPTIONS", "RemovedOptionWarning"]


class ParameterError(ValueError):
    """Raised for an unknown parameter name or an invalid value (message names the key)."""


#: Table 1's domain and counts: N_f fibres, N_a cells and N_Omega PIC boxes in |Omega| = 1300
PAPER_AREA, PAPER_N_FIBERS, PAPER_N_CELLS, PAPER_N_OMEGA = 1300.0, 1600, 190, 1444
#: the counts that follow domain_area when given as 0 (their default)
DERIVED_COUNTS = ("n_fibers", "n_cells_target", "N_omega")


def _paper_count(paper_count: int, area: float) -> int:
    """round(paper_count * area / 1300), at least 1: the paper's density at this area."""
    return max(1, int(round(paper_count * area / PAPER_AREA)))


def _paper_boxes(area: float) -> int:
    """n^2 PIC boxes of the paper's size (side sqrt(1300)/38 = 0.9488): n = round(side / 0.9488)."""
    n = max(1, int(round(math.sqrt(area) / (math.sqrt(PAPER_AREA) / math.sqrt(PAPER_N_OMEGA)))))
    return n * n


def _p(default, desc, source="paper", reason="", symbol=""):
    return field(
        default=default,
        metadata={"desc": desc, "source": source, "reason": reason, "symbol": symbol},
    )


def _d(default, desc, reason, symbol=""):
    """A value the paper does not give (UNKNOWN -> DEFAULT)."""
    return _p(default, desc, "default", reason, symbol)


@dataclass(frozen=True)
class Params:
    # ------------------------------------------------------------------ agents
    n_cells_target: int = _p(0, "number of cells before injury (an outcome of homeostasis); 0: the paper's 190 "
                             "per 1300 units of area, at any domain_area (190 at paper size)", symbol="N_a")
    R_max: float = _p(0.66, "maximal cell radius (30 um)", symbol="R_max")
    R_new: float = _p(0.1, "radius of a newly inseminated cell (~4 um)", symbol="R_new")
    n_fibers: int = _p(0, "number of fibre elements before injury; 0: the paper's 1600 per 1300 units of area, "
                       "at any domain_area (1600 at paper size)", symbol="N_f")
    L_f: float = _p(1.2, "fibre element length (60 um)", symbol="L_f")
    # ------------------------------------------------------ mechanical interactions
    d0: float = _p(0.4, "fibre width: orthogonal repulsion reach (20 um)", symbol="d_0")
    W0: float = _p(10.0, "minimal cell-fibre repulsion strength", symbol="W_0")
    W1: float = _p(15.0, "maximal cell-fibre repulsion strength", symbol="W_1")
    W_ff: float = _p(5.0, "fibre-fibre repulsion strength", symbol="W~")
    c1: float = _d(5.0, "alignment (bending) stiffness of linked fibres",
                   "paper says only c1 > 0; equal to W~ so that fibres bend around cells "
                   "without being floppy (model-notes sec. 11); main calibration knob", symbol="c_1")
    W_cell_law: str = _d("local_nematic", "law for the cell-fibre strength W~_k in [W0, W1]",
                         "paper defers to Peurichard2016; W~_k = W0 + (W1-W0) S_k with S_k = 2 lambda+ - 1 "
                         "the nematic order of fibres within r_al (model-notes sec. 3.3); "
                         "'constant' gives W~_k = W0", symbol="W~_k")
    r_al: float = _d(1.2, "radius of the neighbourhood used for the local alignment S_k",
                     "not in the paper; one fibre length (model-notes sec. 3.3)", symbol="r_al")
    al_min_neighbours: int = _d(3, "below this many fibres in the neighbourhood, W~_k = W0",
                                "isolated fibres must not count as aligned", symbol="")
    repel_linked: bool = _d(True, "linked fibre pairs also repel each other",
                            "the paper's sum has no exclusion; switch kept (model-notes sec. 3.1)")
    pair_count: str = _d("unordered", "'unordered': each fibre pair and each link counted once; "
                         "'ordered': the paper's literal double sums (pairs and links twice)",
                         "the literal sums double count (model-notes sec. 3.1)")
    # ---------------------------------------------------------------- solver
    # the options of the minimiser ecmfate.mechanics.relax (L-BFGS, docs/model.md sec. 2.1); its other
    # numerical constants are module constants of ecmfate.mechanics (model version 11), and REMOVED_OPTIONS below
    # lists the former options
    solver_step: float = _d(1e-3, "first step tau of the minimiser (length^2 per energy unit): the L-BFGS "
                            "initial matrix tau M before the memory holds a pair, and the scaled-gradient step "
                            "tau M r that replaces a quasi-Newton direction whose line search failed",
                            "paper says only 'constrained minimisation' (model-notes sec. 4); later steps are "
                            "scaled by the memory (s.y / y.M y)", symbol="tau")
    solver_theta_factor: float = _d(12.0 / 1.2**2, "the minimiser's metric M = diag(1, 1, factor) per fibre (tau_theta "
                                    "= factor * tau, rod mobility 12/L_f^2); also the metric of the KKT residual and "
                                    "of the link projections",
                                    "tip displacements comparable to centre displacements (model-notes sec. 4)")
    solver_max_step: float = _d(0.05, "cap on any single displacement per iteration (length)",
                                "safety against the 1/r curvature at fibre tips")
    solver_max_iter: int = _d(400, "maximal number of minimiser iterations per relaxation",
                              "model-notes sec. 4 suggests 200-500")
    solver_kink_smoothing: float = _d(0.02, "width delta (in units of d) over which the minimiser rounds the kink "
                                      "of every elementary potential at its support boundary d = g",
                                      "pure numerics: at equilibrium hundreds of pairs sit exactly on a support "
                                      "boundary and plain descent on the exact W stalls there; relax descends on "
                                      "W_delta (each term changed by at most W~ delta / (4 g)) to a stationary point "
                                      "of W_delta. 0: the exact W")
    solver_armijo: float = _d(0.1, "sufficient-decrease constant sigma of the Armijo test "
                              "W(z') <= W(z) + sigma grad W . (z' - z) (on the Lagrangian merit, or on W_delta)",
                              "pure numerics: a trial must earn a fixed fraction of its linear prediction; 1e-4 "
                              "did not change the homeostasis step's iterations (docs/performance.md)")
    solver_projection_trigger: float = _d(0.5, "the link projection runs only when max |Psi| exceeds this "
                                          "fraction of link_tol * L_f",
                                          "pure numerics: hysteresis between trigger and target keeps nearly "
                                          "degenerate link loops from being re-projected (with large moves) at "
                                          "every step")
    solver_link_accept_factor: float = _d(0.9, "accepted iterates keep max |Psi| within this fraction of "
                                          "link_tol * L_f (at least solver_projection_trigger)",
                                          "pure numerics: a cluster whose projection stalls just above the "
                                          "trigger (a nearly singular loop) must still be acceptable, or every "
                                          "step that moves it fails (the fourth slow window, model version 5)")
    solver_residual_rtol: float = _d(0.01, "stop when the relative KKT residual |reduced grad W_delta|_M / "
                                     "max(|grad W_delta|_M, 1) is below this (ecmfate.mechanics.stationarity)",
                                     "the minimiser's target: stationarity to 1 % of the gradient norm")
    solver_lbfgs_memory: int = _d(8, "number of (step, gradient change) pairs kept by the L-BFGS minimiser",
                                  "pure numerics: usual L-BFGS range 5-20")
    overlap_tol: float = _d(1e-3, "allowed relative cell overlap (R_i+R_j-|X_i-X_j|)/(R_i+R_j)",
                            "the tolerance chosen with the first mechanics")
    link_tol: float = _d(1e-3, "allowed link error |Psi_km| / L_f", "the tolerance chosen with the first mechanics")
    neighbour_skin: float = _d(0.3, "Verlet skin added to every cut-off of the neighbour lists",
                               "pure numerics: lists are rebuilt when an agent moved more than skin/2; the sorted "
                               "lists make a trajectory independent of it, and the random streams' key holds it at "
                               "0.3 (model version 8)")
    # -------------------------------------------------------- tissue / links
    chi_l: float = _p(0.1, "link fraction chi_l = nu_l/(nu_l+nu_d)", symbol="chi_l")
    nu_d: float = _p(1e-3, "unlinking frequency per linked pair", symbol="nu_d")
    initial_link_fraction: float = _p(0.4, "probability that a crossing pair of the initial network is linked",
                                      symbol="")
    relink_same_step: bool = _d(False, "a pair whose link broke in a step may relink in the same step",
                                "not in the paper; False makes each pair a two-state Markov chain with one "
                                "transition per step, P(unlink) = 1-exp(-nu_d dt), P(link) = 1-exp(-nu_l dt)")
    # ------------------------------------------------------ biological phenomena
    nu_f: float = _p(1.0, "fibre (diamond) insemination frequency nu_f* (grid value; Table 1 says 'adapted')",
                     symbol="nu_f*")
    P_f: float = _p(0.2, "linking probability of new fibre crossings at creation (grid value)", symbol="P_f")
    nu_R: float = _p(20.0, "injury-signal insemination frequency (4 /day)", symbol="nu_R*")
    nu_D: float = _p(0.5, "injury-signal suppression frequency (0.1 /day)", symbol="nu_D*")
    nu_a: float = _p(0.2, "cell insemination frequency (0.04 /day)", symbol="nu_a*")
    t_g: float = _p(20.0, "mean time for a cell to grow to R_max (100 days)", symbol="t_g")
    rho_g: float = _d(0.5, "growth noise amplitude in R^3 += K_g (1 + eta rho_g)",
                      "not in the paper (model-notes sec. 8.3)", symbol="rho_g")
    growth_noise: str = _d("per_cell", "'per_cell': eta drawn once at birth; 'per_step': redrawn every step",
                           "the paper does not say; per-cell gives heterogeneous growth speeds")
    growth_mean_normalised: bool = _d(True, "use K_g/(1 + rho_g/2) in R^3 += K_g (1 + eta rho_g)",
                                      "the paper calls K_g/dt the mean volumetric growth and R_max^3 dt/K_g the "
                                      "mean growth time, which holds only if the noise has mean 0; with "
                                      "eta ~ U[0,1] the literal rule grows 1 + rho_g/2 times faster "
                                      "(model-notes sec. 8.3). False: the literal rule")
    reject_inside_cells: bool = _d(True, "reject a cell insemination point inside an existing cell "
                                   "(|X - X_j| < R_j + R_new) or overlapping a cell born in the same step",
                                   "not in the paper; avoids coincident centres (model-notes sec. 8.2)")
    L_c0: float = _p(0.6, "critical gradient length", symbol="L_c^0")
    rho_s: float = _p(0.5, "critical agent density", symbol="rho_s")
    h_s: float = _p(0.1, "width of the smoothing function psi", symbol="h_s")
    rho0: float = _d(0.01, "regulariser of the inverse gradient length g = |grad rho|/(rho + rho0)",
                     "not in the paper; must be << 0.05, the density at the wound edge (model-notes sec. 7)",
                     symbol="rho_0")
    poisson_max_probability: float = _d(0.1, "largest acceptance probability 1 - exp(-nu S dt / k) per insemination "
                                        "sample point: k sample points per PIC box are drawn as needed",
                                        "the paper's rule allows at most one event per point and step, which "
                                        "saturates for nu_R* S dt = 0.9 (59 %, effective rate 13 instead of 20); "
                                        "refining the sample keeps the rule and removes the dt dependence; 0 = "
                                        "the paper's N_Omega points always")
    # diamonds of new fibres
    diamond_side: float = _d(1.0, "side of the rhombus of a new fibre diamond",
                             "geometry not in the paper: L_f - 2 * overhang (model-notes sec. 8.4)", symbol="s_r")
    diamond_half_angle: float = _d(math.pi / 6, "half-angle between each side and the major axis",
                                   "not in the paper (model-notes sec. 8.4)", symbol="alpha")
    diamond_links: str = _d("P_f", "links at a new diamond's four vertex crossings: 'P_f' (each linked with "
                            "probability P_f, like every other crossing of a new fibre) or 'always' (all four "
                            "linked at birth, model versions 1-10)",
                            "the paper: 'the insemination of a new fiber is modeled by the insemination of a "
                            "group of 4 fiber elements organized in linked diamond configurations' and 'newly "
                            "inseminated fibers can link with their neighbors when they intersect with a fixed "
                            "probability P_f, at the time they are created'; the two sentences allow either "
                            "reading; 'always' makes the regular wound's cell count independent of P_f, against "
                            "the paper's results, 'P_f' lets it fall as P_f rises (model version 11; docs/model.md "
                            "sec. 3 and 6.6)")
    # -------------------------------------------------------------- signals (SPH)
    h_sph: float = _p(0.4, "SPH kernel radius h = L_f/3", symbol="h")
    rho_R_star: float = _d(1.0, "SPH regulariser rho_R*", "not in the paper (model-notes sec. 8.5)",
                           symbol="rho_R*")
    d0_sph: float = _d(1.0, "SPH diffusion strength (the paper reuses the symbol d0)",
                       "not in the paper (model-notes sec. 8.5)", symbol="d_0 (SPH)")
    m_sph: float = _d(1.0, "SPH particle mass m_j", "not in the paper (model-notes sec. 8.5)", symbol="m_j")
    D_radius: float = _p(0.3, "radius L_f/4 of the ball of fibres entering D(X)", symbol="L_f/4")
    cfl: float = _p(0.5, "CFL constant C <= 1/2 of the SPH sub-steps", symbol="C")
    sph_boundary_x: str = _d("periodic", "signal boundary in x: 'periodic' (like the mechanics) or 'neumann' "
                             "(reflect at +-x_max, mirror ghost particles in the SPH sums)",
                             "the paper says Neumann in x, periodic in y; but the tissue is periodic and "
                             "x = +-x_max lies in intact tissue, so a wall there is artificial "
                             "(model-notes sec. 8.5)")
    sph_max_substeps: int = _d(10000, "cap on the SPH CFL sub-steps in one mechanical step",
                               "numerical safety only; reaching it emits a RuntimeWarning and drops the rest "
                               "of the step's transport")
    # ------------------------------------------------------------------ numerics
    domain_area: float = _p(1300.0, "area of the periodic square domain (2.6 mm^2)", symbol="|Omega|")
    N_omega: int = _p(0, "number of PIC boxes (and sample points per step); 0: boxes of the paper's size "
                      "(|Omega|/N_Omega = 1300/1444) at any domain_area, n x n with n = round(side / 0.9488) "
                      "(1444 at paper size)", symbol="N_Omega")
    dt: float = _d(0.05, "time step (t_ref)",
                   "not in the paper; chosen by the dt vs dt/2 sensitivity check in docs/model.md",
                   symbol="Delta t")
    t_homeostasis: float = _d(40.0, "duration of the homeostasis phase (t_ref)",
                              "not in the paper: cells are born within ~3 t_ref and reach R_max ~20 t_ref "
                              "later (model-notes sec. 9.1)", symbol="t_hom")
    cell_population_cap: str = _d("never", "no cell insemination while the tissue holds n_cells_target cells: "
                                  "'never' (the paper's nu_a(X) alone), 'homeostasis' (before the injury "
                                  "only) or 'always' (homeostasis and reconstruction, model versions 1-10)",
                                  "the paper gives N_a = 190 as an outcome but not the mechanism; with the cap the "
                                  "intact half takes the wound's births and the wound's cell count is the same at "
                                  "every P_f; nu_a(X) alone (with density_smoothing_length 2) ends the homeostasis "
                                  "at 280-360 cells at paper size, 1.5-1.9x Table 1's N_a (model version 11; "
                                  "docs/model.md sec. 6.6)")
    homeostasis_start: str = _d("inseminate", "how the homeostasis gets its cells: 'inseminate' (none at t = 0, "
                                "nu_a(X) inseminates them) or 'seeded' (n_cells_target cells of radius R_new at "
                                "uniform positions at t = 0, growing; nu_a(X) still acts)",
                                "the paper says only that the tissue is brought to equilibrium before the cut; "
                                "'inseminate' is the model-notes sec. 9.1 reading; 'seeded' is a calibration "
                                "variant that gives every cell the same time to grow and organise")
    density_smoothing_length: float = _d(2.0, "Gaussian smoothing length of the PIC densities rho, rho_l, rho_R "
                                         "entering nu_a(X) (0: off, the paper's raw PIC fields, model versions 1-10)",
                                         "not in the paper: on the raw 38 x 38 PIC field (box 0.95, a cell covers "
                                         "about one box) nu_a(X) alone never stops inseminating (648-656 cells after "
                                         "40 t_ref); smoothing over about two boxes averages the densities over a "
                                         "cell's neighbourhood, and nu_a(X) settles by itself (model version 11; "
                                         "2, 4 and 8 screened, docs/model.md sec. 6.6)", symbol="l_s")
    t_reconstruction: float = _p(80.0, "duration of the reconstruction phase after the injury (t_ref)")
    record_every: int = _d(5, "write one time-series row every this many steps",
                           "output only: every 0.25 t_ref at dt 0.05 resolves every process of the study "
                           "(t_g = 1 t_ref, 1/nu_D* >= 1) while a recorded step's band diagnostics (a crossing "
                           "search, ~1 ms at paper size) stay ~2 % of the run instead of ~15 %")
    snapshot_every: float = _d(10.0, "regular snapshot interval (t_ref)", "output size only")
    snapshot_times: tuple = _d((0.2, 10.0, 20.0, 80.0), "extra snapshot times after the start of a phase",
                               "the figure columns (model-notes sec. 12)")
    # -------------------------------------------------------------- quantifiers
    eps_a_factor: float = _p(0.5, "cell-neighbour tolerance eps_a = factor * max(R_i, R_j)", symbol="eps_a")
    tau_f: float = _p(1.0 / 3.0, "fibre-neighbour ellipse parameter", symbol="tau_f")
    E0: float = _p(0.6, "normalisation of E in Upsilon")
    A0: float = _p(0.2, "normalisation of A in Upsilon")
    N_C0: float = _p(10.0, "normalisation of N_C in Upsilon")
    N_E0: float = _p(0.2, "normalisation of N_E in Upsilon")
    A_min_cluster_size: int = _d(1, "fibre clusters smaller than this are left out of A (1: all count)",
                                 "the paper's A counts singletons with lambda+ = 1; model-notes sec. 10 asks "
                                 "for an option to drop clusters of size < 2", symbol="")

    # ------------------------------------------------------------ validation
    def __post_init__(self):
        # the counts of Table 1 are densities of its 1300-unit domain: 0 (the default) derives them for
        # this domain_area, so that a smaller or larger tissue keeps the paper's densities and PIC
        # resolution (at paper size: exactly 1600, 190 and 1444). The names derived are remembered, so
        # that replace(domain_area=...) derives them again.
        auto = []
        if isinstance(self.domain_area, (int, float)) and not isinstance(self.domain_area, bool) \
                and self.domain_area > 0:
            for name, value in (("n_fibers", _paper_count(PAPER_N_FIBERS, self.domain_area)),
                                ("n_cells_target", _paper_count(PAPER_N_CELLS, self.domain_area)),
                                ("N_omega", _paper_boxes(self.domain_area))):
                if getattr(self, name) == 0 and not isinstance(getattr(self, name), bool):
                    object.__setattr__(self, name, value)
                    auto.append(name)
        object.__setattr__(self, "_derived", frozenset(auto))
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float) and isinstance(v, bool):
                raise ParameterError(f"parameter {f.name!r}: expected a number, got {v!r}")
        positive = ["R_max", "R_new", "L_f", "d0", "domain_area", "dt", "h_sph", "t_g", "solver_step",
                    "h_s", "rho_s", "N_omega", "r_al", "diamond_side", "D_radius", "cfl"]
        for name in positive:
            if not getattr(self, name) > 0:
                raise ParameterError(f"parameter {name!r} must be > 0, got {getattr(self, name)!r}")
        nonneg = ["W0", "W1", "W_ff", "c1", "nu_d", "nu_f", "nu_R", "nu_D", "nu_a", "rho_g", "rho0",
                  "rho_R_star", "d0_sph", "m_sph", "t_homeostasis", "t_reconstruction", "n_fibers",
                  "overlap_tol", "link_tol", "neighbour_skin", "snapshot_every", "density_smoothing_length"]
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ParameterError(f"parameter {name!r} must be >= 0, got {getattr(self, name)!r}")
        for name in ("chi_l", "P_f", "initial_link_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ParameterError(f"parameter {name!r} must lie in [0, 1], got {v!r}")
        if self.chi_l >= 1.0:
            raise ParameterError("parameter 'chi_l' must be < 1 (nu_l = chi_l/(1-chi_l) nu_d)")
        if self.W1 < self.W0:
            raise ParameterError(f"parameter 'W1' ({self.W1}) must be >= 'W0' ({self.W0})")
        if self.R_new > self.R_max:
            raise ParameterError(f"parameter 'R_new' ({self.R_new}) must be <= 'R_max' ({self.R_max})")
        if self.W_cell_law not in ("local_nematic", "constant"):
            raise ParameterError("parameter 'W_cell_law' must be 'local_nematic' or 'constant', "
                                 f"got {self.W_cell_law!r}")
        if self.pair_count not in ("unordered", "ordered"):
            raise ParameterError(f"parameter 'pair_count' must be 'unordered' or 'ordered', got {self.pair_count!r}")
        if self.cell_population_cap not in ("always", "homeostasis", "never"):
            raise ParameterError("parameter 'cell_population_cap' must be 'always', 'homeostasis' or 'never', "
                                 f"got {self.cell_population_cap!r}")
        if self.diamond_links not in ("always", "P_f"):
            raise ParameterError(f"parameter 'diamond_links' must be 'always' or 'P_f', got {self.diamond_links!r}")
        if self.homeostasis_start not in ("inseminate", "seeded"):
            raise ParameterError("parameter 'homeostasis_start' must be 'inseminate' or 'seeded', "
                                 f"got {self.homeostasis_start!r}")
        if self.growth_noise not in ("per_cell", "per_step"):
            raise ParameterError("parameter 'growth_noise' must be 'per_cell' or 'per_step', "
                                 f"got {self.growth_noise!r}")
        if self.sph_boundary_x not in ("periodic", "neumann"):
            raise ParameterError("parameter 'sph_boundary_x' must be 'periodic' or 'neumann', "
                                 f"got {self.sph_boundary_x!r}")
        if not self.solver_projection_trigger <= self.solver_link_accept_factor <= 1.0:
            raise ParameterError("parameter 'solver_link_accept_factor' must lie in [solver_projection_trigger, 1], "
                                 f"got {self.solver_link_accept_factor!r}")
        if self.sph_max_substeps < 1:
            raise ParameterError("parameter 'sph_max_substeps' must be >= 1")
        if self.record_every < 1:
            raise ParameterError("parameter 'record_every' must be >= 1")
        if self.box_length < 4 * max(self.L_f, self.R_max * 2 + 2 * self.d0):
            raise ParameterError(f"parameter 'domain_area' ({self.domain_area}) is too small: the box side "
                                 f"{self.box_length:.3g} must exceed 4 interaction ranges")

    # -------------------------------------------------------------- derived
    @property
    def box_length(self) -> float:
        """Side 2 x_max of the periodic square Omega = [-x_max, x_max)^2."""
        return math.sqrt(self.domain_area)

    @property
    def x_max(self) -> float:
        return 0.5 * self.box_length

    @property
    def nu_l(self) -> float:
        """Linking frequency per crossing unlinked pair: nu_l = chi_l/(1 - chi_l) nu_d.

        (The paper's t_l = chi/(1-chi) t_d is inverted; model-notes sec. 6.)"""
        return self.chi_l / (1.0 - self.chi_l) * self.nu_d

    @property
    def K_g(self) -> float:
        """Growth per step: t_g = R_max^3 dt / K_g, so K_g = R_max^3 dt / t_g."""
        return self.R_max**3 * self.dt / self.t_g

    def g(self, d0_eff: float) -> float:
        """Support size g(d0) = 2 sqrt(L_f^2/4 + d0^2) of the elliptic potential."""
        return 2.0 * math.sqrt(0.25 * self.L_f**2 + d0_eff**2)

    @property
    def pic_n(self) -> int:
        """Number of PIC boxes per side: N_Omega = n^2 (38 x 38 for the paper)."""
        return max(1, int(round(math.sqrt(self.N_omega))))

    @property
    def pic_spacing(self) -> float:
        return self.box_length / self.pic_n

    @property
    def sample_area(self) -> float:
        """S = |Omega| / N_Omega, the area attached to one insemination sample point."""
        return self.domain_area / self.N_omega

    # -------------------------------------------------------------- I/O helpers
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["snapshot_times"] = list(self.snapshot_times)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    #: parameters that first matter after the injury (the homeostasis never reads them)
    RECONSTRUCTION_ONLY = ("t_reconstruction", "nu_f", "P_f", "nu_R", "nu_D", "diamond_side", "diamond_half_angle",
                           "diamond_links",
                           "h_sph", "rho_R_star", "d0_sph", "m_sph", "D_radius", "cfl",
                           "sph_boundary_x", "sph_max_substeps")
    #: parameters read only by the quantifiers
    QUANTIFIER_ONLY = ("eps_a_factor", "tau_f", "E0", "A0", "N_C0", "N_E0", "A_min_cluster_size")

    @classmethod
    def stage_of(cls, name: str) -> str:
        """The first pipeline stage that reads parameter ``name``: "homeostasis",
        "reconstruction", "quantify" or "output" (used by the workflow so that an override
        reruns only the stages that depend on it)."""
        if name not in cls.names():
            raise ParameterError(f"unknown parameter name {name!r}")
        if name in cls.OUTPUT_ONLY:
            return "output"
        if name in cls.RECONSTRUCTION_ONLY:
            return "reconstruction"
        if name in cls.QUANTIFIER_ONLY:
            return "quantify"
        return "homeostasis"

    #: parameters that only decide what is written, never the trajectory
    OUTPUT_ONLY = ("record_every", "snapshot_every", "snapshot_times")

    def physics_json(self) -> str:
        """Canonical JSON of every parameter that can change a trajectory (random streams are
        keyed on it, so changing only the output cadence or a quantifier setting keeps the
        trajectory)."""
        d = {k: v for k, v in self.to_dict().items() if k not in self.OUTPUT_ONLY and k not in self.QUANTIFIER_ONLY}
        for k, neutral in self.ADDED_OPTIONS.items():  # at the value that reproduces the model before them
            if d[k] == neutral:                           # they leave its streams (and trajectories) unchanged
                del d[k]
        return json.dumps(d, sort_keys=True)

    #: options added after the random streams were fixed, each with the value that reproduces the model
    #: before it: they enter :meth:`physics_json` only when they differ from it, so that adding them
    #: changed no trajectory (and a config that sets these values reproduces model version 10's runs).
    #: A file written before an option existed is read with this value (:meth:`from_json`).
    ADDED_OPTIONS = {"homeostasis_start": "inseminate", "density_smoothing_length": 0.0, "diamond_links": "always",
                     "solver_link_accept_factor": 0.9}

    def stream_key(self) -> str:
        """The key of the random streams (:func:`ecmfate.rng.stream`): :meth:`physics_json` with the
        minimiser's options (every ``solver_*``) left out and, in their place, :data:`STREAM_KEY_SOLVER`,
        the options and values the key held when the streams were fixed (model versions 3-6), and
        ``"solver_method": "lbfgs"`` (the option that chose the minimiser until model version 11). They decide
        how closely each step reaches its constrained minimum, not the model: a run with a tighter
        tolerance draws the same random numbers as the default run, so that a difference between the
        two is the minimiser's and not another sample's (model version 7; before it, a tolerance changed
        every draw). The Verlet skin of the neighbour lists is held too (at 0.3, model version 8): the
        sorted lists make a trajectory independent of it (tests/test_diagnostics.py). Default runs keep
        their streams (the key is the same string as before model version 11; tests/test_core.py pins it)."""
        d = {k: v for k, v in json.loads(self.physics_json()).items() if not k.startswith("solver_")}
        d["neighbour_skin"] = STREAM_KEY_SKIN
        d.update(STREAM_KEY_SOLVER)
        d["solver_method"] = "lbfgs"
        return json.dumps(d, sort_keys=True)

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None = None, **overrides) -> "Params":
        """Build from a (partial) mapping: missing names take defaults, unknown names are refused (a
        removed minimiser option, :data:`REMOVED_OPTIONS`, with its own message)."""
        merged = dict(values or {})
        merged.update(overrides)
        known = {f.name: f for f in fields(cls)}
        removed = sorted(set(merged) & set(REMOVED_OPTIONS))
        if removed:
            raise ParameterError("removed parameter name(s): " + ", ".join(map(repr, removed)) + " (relax "
                                 "has one minimiser, L-BFGS, and these are constants of ecmfate.mechanics now; "
                                 "docs/model.md sec. 2.1)")
        unknown = sorted(set(merged) - set(known))
        if unknown:
            import difflib

            hints = []
            for u in unknown:
                close = difflib.get_close_matches(u, known, n=1)
                hints.append(f"{u!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise ParameterError("unknown parameter name(s): " + ", ".join(hints))
        clean = {}
        for name, value in merged.items():
            clean[name] = _coerce(known[name], value)
        return cls(**clean)

    def replace(self, **changes) -> "Params":
        """A copy with ``changes``; counts derived from domain_area (:data:`DERIVED_COUNTS` left at 0)
        are derived again for the new domain_area unless given."""
        base = self.to_dict()
        for name in getattr(self, "_derived", ()):
            base[name] = 0
        return Params.from_dict({**base, **changes})

    @property
    def derived_counts(self) -> frozenset:
        """The names among :data:`DERIVED_COUNTS` that were derived from domain_area (given as 0)."""
        return self._derived

    @classmethod
    def from_json(cls, text: str) -> "Params":
        """Parameters as written to a file (:meth:`to_json`). A file written before model version 11 also holds
        the removed minimiser options (:data:`REMOVED_OPTIONS`): they are dropped, silently where they
        hold the value every default run had, with a :class:`RemovedOptionWarning` naming them where
        the run set another (a run the minimiser of today would not reproduce)."""
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ParameterError(f"parameters are not valid JSON: {exc}") from None
        if not isinstance(values, dict):
            raise ParameterError("parameters JSON must be an object")
        for name, neutral in cls.ADDED_OPTIONS.items():  # written before the option existed
            values.setdefault(name, neutral)
        changed = []
        for name in sorted(set(values) & set(REMOVED_OPTIONS)):
            value = values.pop(name)
            if value != REMOVED_OPTIONS[name]:
                changed.append(f"{name} = {value!r} (today: {REMOVED_OPTIONS[name]!r})")
        if changed:
            warnings.warn("parameters: the run set removed minimiser options, which this ecmfate "
                          "ignores: " + ", ".join(changed), RemovedOptionWarning, stacklevel=2)
        return cls.from_dict(values)


_DEFAULTS = {f.name: f.default for f in fields(Params)}


class RemovedOptionWarning(UserWarning):
    """A file's parameters set a removed option (:data:`REMOVED_OPTIONS`) to another value than today's."""


#: the minimiser options removed in model version 11 (one minimiser, few options), each with the value every
#: default run had (today's behaviour): ``solver_method`` chose between L-BFGS and the projected
#: gradient of model version 2, whose own options (``solver_energy_rtol``, ``solver_energy_atol``,
#: ``solver_step_max_factor``) went with it; the others are module constants of ecmfate.mechanics now
#: (``solver_min_step_factor``: minimiser.MIN_STEP_FACTOR; ``solver_projection_iter``,
#: ``solver_projection_tol_factor``, ``solver_gs_sweeps``, ``solver_cg_rtol``, ``solver_cg_max_iter``,
#: ``solver_newton_settle``: PROJECTION_ITER ... NEWTON_SETTLE of the projections;
#: ``solver_residual_force_floor``: stationarity.RESIDUAL_FORCE_FLOOR), and the two safeguards
#: ``solver_projection_guard`` and ``solver_hold_stalled_clusters`` always act. Files that hold them are
#: still read (:meth:`Params.from_json`); ``from_dict`` (the command line, config files) refuses them.
REMOVED_OPTIONS = {
    "solver_method": "lbfgs", "solver_energy_rtol": 1e-4, "solver_energy_atol": 1e-6, "solver_step_max_factor": 16.0,
    "solver_min_step_factor": 2.0**-20, "solver_projection_iter": 200, "solver_projection_tol_factor": 0.01,
    "solver_gs_sweeps": 50, "solver_cg_rtol": 1e-5, "solver_cg_max_iter": 1000, "solver_residual_force_floor": 1.0,
    "solver_projection_guard": True, "solver_newton_settle": 0.5, "solver_hold_stalled_clusters": True,
}

#: the minimiser options in the random streams' key of model versions 3-6, at their values there
#: (:meth:`Params.stream_key` holds them at these, whatever a run sets)
STREAM_KEY_SOLVER = {
    "solver_armijo": 0.1, "solver_cg_max_iter": 1000, "solver_cg_rtol": 1e-05, "solver_energy_atol": 1e-06,
    "solver_energy_rtol": 0.0001, "solver_gs_sweeps": 50, "solver_kink_smoothing": 0.02, "solver_lbfgs_memory": 8,
    "solver_max_iter": 400, "solver_max_step": 0.05, "solver_min_step_factor": 2.0**-20,
    "solver_projection_iter": 200, "solver_projection_tol_factor": 0.01, "solver_projection_trigger": 0.5,
    "solver_residual_rtol": 0.01, "solver_step": 0.001, "solver_step_max_factor": 16.0,
    "solver_theta_factor": 8.333333333333334,
}


#: the Verlet skin in the random streams' key of model versions 1-7 (:meth:`Params.stream_key` holds it)
STREAM_KEY_SKIN = 0.3


def _coerce(f: dataclasses.Field, value: Any) -> Any:
    """Convert a value (possibly a string from the CLI) to the field's type, or raise ParameterError."""
    default = f.default
    name = f.name
    try:
        if isinstance(default, bool):
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            if isinstance(value, (bool, int)) and value in (0, 1):
                return bool(value)
            raise ValueError(value)
        if isinstance(default, int):
            if isinstance(value, bool):
                raise ValueError(value)
            if isinstance(value, str):
                value = float(value)
            if isinstance(value, float):
                if not value.is_integer():
                    raise ValueError(value)
                value = int(value)
            if not isinstance(value, int):
                raise ValueError(value)
            return int(value)
        if isinstance(default, float):
            if isinstance(value, bool):
                raise ValueError(value)
            out = float(value)
            if not math.isfinite(out):
                raise ValueError(value)
            return out
        if isinstance(default, tuple):
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            return tuple(sorted(float(v) for v in value))
        if isinstance(default, str):
            if not isinstance(value, str):
                raise ValueError(value)
            return value
    except (TypeError, ValueError):
        raise ParameterError(
            f"parameter {name!r}: cannot use {value!r} (expected {type(default).__name__})"
        ) from None
    return value


def parameter_table(params: Params | None = None) -> list[dict[str, Any]]:
    """Rows (name, symbol, value, description, source, reason) for Table 1 and the docs."""
    params = params or Params()
    rows = []
    for f in fields(Params):
        rows.append(
            {
                "name": f.name,
                "symbol": f.metadata.get("symbol", ""),
                "value": getattr(params, f.name),
                "description": f.metadata.get("desc", ""),
                "source": f.metadata.get("source", "paper"),
                "reason": f.metadata.get("reason", ""),
            }
        )
    return rows
