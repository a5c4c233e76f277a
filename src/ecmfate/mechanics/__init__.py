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

Minimiser (:func:`relax`): L-BFGS on the KKT-reduced gradient (the gradient with its components
along the link constraints and the touching cells' contacts removed), in the mobility metric
M = diag(1, 1, solver_theta_factor) per fibre. Each trial step (every agent's displacement capped at
solver_max_step) is projected back onto the constraints by nonlinear Gauss-Seidel sweeps
(SHAKE / position-based-dynamics style; a Newton projection where a nearly degenerate loop of
links makes the sweeps stall) and accepted on an Armijo test. The descent runs on W_delta, W with
the kink of every elementary term at its support boundary rounded over a width
delta = solver_kink_smoothing (a Huber function, see :func:`_term`): at equilibrium hundreds of
pairs sit exactly on a support boundary, where descent on W itself stalls with a vanishing step.
It stops at a relative KKT residual <= solver_residual_rtol (:mod:`.stationarity`). See
:func:`relax` and :func:`~.minimiser._loop_lbfgs`.

Numba kernels run over Verlet neighbour lists (:class:`NeighbourLists`); every kernel has a
NumPy twin (``*_reference``) over all pairs that the tests compare it with. Pair lists are kept
sorted so that the summation order, hence every result, depends only on the set of interacting
pairs and not on where the agents sit in the box (bit-identical after rebuilds, and translation
invariant up to rounding of the positions themselves).

Package layout (one file per concern, each kernel's NumPy twin in its module): :mod:`.neighbour_lists`
(Verlet lists shared by all), :mod:`.energy` (W, its gradient), :mod:`.strength` (the cell-fibre
strength law), :mod:`.links` (link errors, clusters, the link projections), :mod:`.tangent` (the
tangent projection: J M J^T per cluster), :mod:`.constraints` (the cell projection and the projection
of a trial), :mod:`.stationarity` (the KKT residual, the stopping test), :mod:`.steps` (the kernels of
one iteration), :mod:`.minimiser` (:func:`relax`). The numerical constants (module constants, the
options of Params until model version 11) are documented where they are used and in docs/model.md sec. 2.1.
"""

from __future__ import annotations

from .constraints import (  # noqa: F401
                          GS_SWEEPS,
                          NEWTON_SETTLE,
                          PROJECTION_ITER,
                          PROJECTION_TOL_FACTOR,
                          _cell_overlaps,
                          _project,
                          _project_cells_kernel,
                          _violations,
                          constraint_violations,
                          project_cells_reference,
                          project_constraints,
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
from .links import (  # noqa: F401
                          NEWTON_STALL_RTOL,
                          _cluster_link_errors,
                          _cluster_links,
                          _clusters_above,
                          _link_clusters,
                          _link_error,
                          _link_errors_max,
                          _links_offset_residual,
                          _links_residual,
                          _project_links_gs,
                          _project_links_newton,
                          link_clusters_reference,
                          links_jacobian_reference,
                          links_residual_reference,
                          project_links_gs_reference,
                          project_links_newton_reference,
)
from .minimiser import (  # noqa: F401
                          MIN_STEP_FACTOR,
                          RelaxError,
                          RelaxInfo,
                          _fibre_clusters,
                          _finite,
                          _warm_mu,
                          relax,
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
from .stationarity import (  # noqa: F401
                          RESIDUAL_FORCE_FLOOR,
                          _contact_nnls,
                          _residual,
                          stationarity_reference,
                          stationarity_residual,
)
from .steps import _directional, _trial_step, directional_reference, trial_step_reference  # noqa: F401
from .strength import _nematic_sums, cell_fiber_strength, cell_fiber_strength_reference  # noqa: F401
from .tangent import (  # noqa: F401
                          CG_MAX_ITER,
                          CG_RTOL,
                          DIRECT_MAX_LINKS,
                          _links_chol_solve,
                          _links_factor,
                          _links_geometry,
                          _links_JM,
                          _links_JT,
                          _links_pcg,
                          _links_prepare,
                          _links_solve,
                          _links_update,
                          _tangent_links,
                          _tangent_links_prepared,
                          tangent_projection_reference,
)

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
