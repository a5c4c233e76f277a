"""Mechanics: the energy W = W_pot + W_al, its gradient, the cell-fibre strength law and the
constrained minimiser (paper, appendix "Mechanical potential" and "Constraints").

Energy (paper eqs. pot, potpot, potal, Wrep)::

    W(C, F) = sum_i sum_k W(X_i, Y_k, theta_k, d0 + R_i, W~_k)                 cell-fibre
            + sum_{k<f} [W(Y_k, Y_f, theta_f, 2 d0, W~) + W(Y_f, Y_k, theta_k, 2 d0, W~)]   fibre-fibre
            + c1 sum_{(k,m) linked} sin^2(theta_k - theta_m)                   alignment

    W(X, Y, theta, d0, W~) = W~/g(d0) (g(d0) - d(X, Y, theta))  if d <= g(d0), else 0
    d(X, Y, theta) = |X - Y + L_f/2 omega(theta)| + |X - Y - L_f/2 omega(theta)|
    g(d0) = 2 sqrt(L_f^2/4 + d0^2)

with the minimal image for every difference vector (periodic box ``tissue.box_length``).
``params.pair_count == "ordered"`` doubles the fibre-fibre and alignment sums (the paper's
literal double sums, model-notes sec. 3.1); ``params.repel_linked = False`` leaves linked
pairs out of the fibre-fibre repulsion.

Constraints (paper eqs. Phi, P): cells do not overlap, |X_i - X_j| >= R_i + R_j, and every
link keeps its attachment point, Psi_km = Y_k + ell_km omega_k - Y_m - ell_mk omega_m = 0.

Minimiser (:func:`relax`): projected gradient with an Armijo line search. One iteration takes
a step z - tau M g (mobility M = 1 for positions, solver_theta_factor for angles; every agent's
displacement capped at solver_max_step), where g is the gradient with its component along the
link constraints removed (tangent-space projection, block-diagonal PCG over the clusters of
linked fibres), projects the trial back onto the constraints by nonlinear Gauss-Seidel sweeps
(SHAKE / position-based-dynamics style; Newton-PCG when a nearly degenerate loop of links makes
the sweeps stall), and accepts it only on sufficient decrease; otherwise tau is halved. The
descent runs on W_delta, W with the kink of every elementary term at its support boundary
rounded over a width delta = solver_kink_smoothing (a Huber function, see :func:`_term`): at
equilibrium hundreds of pairs sit exactly on a support boundary, where descent on W itself
stalls with a vanishing step. The iterate with the lowest exact W is returned. See
:func:`relax` for the stopping rule and the fixed-point (KKT) property.

Numba kernels run over Verlet neighbour lists (:class:`NeighbourLists`); every kernel has a
NumPy twin (``*_reference``) over all pairs that the tests compare it with. Pair lists are kept
sorted so that the summation order, hence every result, depends only on the set of interacting
pairs and not on where the agents sit in the box (bit-identical after rebuilds, and translation
invariant up to rounding of the positions themselves).

Package layout (one file per concern): :mod:`.neighbour_lists` (Verlet lists shared by all),
:mod:`.energy` (W, its gradient, the NumPy twin), :mod:`.strength` (the cell-fibre strength law),
:mod:`.constraints` (projections and their twins), :mod:`.minimiser` (:func:`relax`).
"""

from __future__ import annotations

from .constraints import (  # noqa: F401
                          DIRECT_MAX_LINKS,
                          _cell_overlaps,
                          _cluster_link_errors,
                          _cluster_links,
                          _clusters_above,
                          _link_clusters,
                          _link_error,
                          _link_errors_max,
                          _links_chol_solve,
                          _links_factor,
                          _links_geometry,
                          _links_JM,
                          _links_JT,
                          _links_offset_residual,
                          _links_pcg,
                          _links_prepare,
                          _links_residual,
                          _links_solve,
                          _links_update,
                          _project,
                          _project_cells_kernel,
                          _project_links_gs,
                          _project_links_newton,
                          _tangent_links,
                          _tangent_links_prepared,
                          _violations,
                          constraint_violations,
                          link_clusters_reference,
                          links_jacobian_reference,
                          links_residual_reference,
                          project_cells_reference,
                          project_constraints,
                          project_links_gs_reference,
                          project_links_newton_reference,
                          tangent_projection_reference,
)
from .energy import (  # noqa: F401
                          _check_smoothing,
                          _elementary_reference,
                          _energy_grad_kernel,
                          _eval,
                          _factors,
                          _strengths,
                          _term,
                          elementary_potential,
                          energy,
                          energy_and_gradient,
                          energy_and_gradient_reference,
                          energy_terms,
)
from .minimiser import (  # noqa: F401
                          RelaxError,
                          RelaxInfo,
                          _directional,
                          _fibre_clusters,
                          _finite,
                          _trial_step,
                          _warm_mu,
                          directional_reference,
                          relax,
                          trial_step_reference,
)
from .neighbour_lists import (  # noqa: F401
                          NeighbourLists,
                          _build_arrays,
                          _max_displacement,
                          _params_key,
                          _reach_cf,
                          _reach_ff,
                          _rebuild,
                          _sorted_pairs,
                          build_neighbour_lists,
                          max_displacement_reference,
                          update_neighbour_lists,
)
from .stationarity import _contact_nnls, _residual, stationarity_reference, stationarity_residual  # noqa: F401
from .strength import _nematic_sums, cell_fiber_strength, cell_fiber_strength_reference  # noqa: F401

__all__ = [
    "NeighbourLists", "RelaxInfo", "RelaxError",
    "build_neighbour_lists", "update_neighbour_lists",
    "energy", "energy_and_gradient", "energy_terms", "energy_and_gradient_reference",
    "elementary_potential",
    "cell_fiber_strength", "cell_fiber_strength_reference",
    "constraint_violations", "project_constraints", "relax",
    "link_clusters_reference", "tangent_projection_reference", "project_cells_reference",
    "project_links_gs_reference", "project_links_newton_reference", "links_residual_reference",
    "links_jacobian_reference", "trial_step_reference", "directional_reference", "max_displacement_reference",
    "stationarity_residual", "stationarity_reference",
]
