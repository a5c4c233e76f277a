"""ecmfate: 2D individual-based model of adipose tissue repair.

Re-implementation of Peurichard et al., "Extra-cellular matrix rigidity may dictate the
fate of injury outcome", J. Theor. Biol. 469 (2019) 127-136.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ecmfate")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0"

#: Bumped by hand whenever a change alters simulation results; the workflow passes it to
#: the simulation rules as a ``params:`` value so that such a change reruns them.
#: 2: insemination by exact thinning, half-shell pair order, idempotent wrapping, psi without
#: scipy, random streams no longer keyed on quantifier settings (same model, other random draws).
#: 3: the converged minimiser (solver_method = "lbfgs", KKT residual <= 0.01 at every step) is the
#: default (issue 12).
#: 4: lbfgs shortens first the steps of the link clusters whose projection moved further than their
#: step when a trial fails the merit test; its memory key ignores the sign of the abscissae.
#: 5: accepted iterates may keep link errors up to solver_link_accept_factor (0.9) * link_tol, above
#: the projection trigger (0.5), so that a cluster whose projection stalls just above the trigger
#: no longer blocks every step; a trial passing the plain Armijo test on W_delta is accepted even
#: where the Lagrangian merit fails (multipliers of 1e9 on nearly singular linkages); the residual
#: is relative to max(|grad W_delta|, solver_residual_force_floor), absolute in force-free states.
#: 6: the two options of version 5 leave the random streams unchanged at their defaults (version
#: 2-4's draws again; projected_gradient reproduces version 2's trajectories bit for bit); the
#: residual's norms and the merit's link term are summed by numba kernels in index order (other
#: round-off; the recorded relax_residual of projected_gradient differs by at most 2.2e-16).
#: 7: the random streams' key holds the minimiser's numerical options at their version 3-6 values
#: (Params.stream_key): default runs are version 6's bit for bit, and a run with another tolerance or
#: with solver_projection_guard draws the same numbers (before, such a run drew other ones).
#: 8: the per-cluster Newton projection of lbfgs stops once the clusters are below half the trigger
#: and converge slower than halving sum |Psi|^2 (solver_newton_settle: it crept along the floor of
#: nearly inconsistent flattened loops, moving fibres by up to a fibre length, the cause of the v7
#: grid's slow windows), and solver_projection_guard is on: other trajectories, the same draws.
#: 9: a link cluster whose per-cluster Newton projection ends above its settle level (a nearly
#: inconsistent loop, least-squares floor between the settle level and the trigger) is projected for
#: the rest of the relax only above the acceptance bound (solver_raise_stalled_trigger: the v8 grid's
#: third kind of slow window); runs in which no cluster stalls so are version 8's bit for bit.
#: 10: instead, such a cluster is held for the rest of the relax at the link errors of the iterate
#: it had (every trial projected back onto that Psi, not onto Psi = 0: a set through the iterate, where
#: Psi = 0 had only a least-squares floor; solver_hold_stalled_clusters). Version 9's raised trigger
#: met the same stall at the acceptance bound (the v9 grid's fourth kind of slow window).
MODEL_VERSION = "10"

from .params import ParameterError, Params  # noqa: E402
from .state import Tissue  # noqa: E402

__all__ = ["Params", "ParameterError", "Tissue", "__version__", "MODEL_VERSION"]
