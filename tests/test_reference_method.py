"""The reference method reproduces model version 2 bit for bit (issue 12: "keep today's projected
gradient as the reference method").

``tests/data/projected_gradient_v2_protocol.npz`` holds every array of a short protocol run with
``solver_method = "projected_gradient"`` (a small dynamic tissue: homeostasis of 2 t_ref, the cut,
1 t_ref of reconstruction, seed 3), written by :func:`reference_protocol` at commit c4328c0, the
last commit of model version 2 (6a8e6c0 writes the same file):

    git worktree add /tmp/v2 c4328c0
    PYTHONPATH=/tmp/v2/src:tests python -c "import test_reference_method as t; t.write_reference()"

Options added since (model versions 3-6) leave the random streams and this method unchanged at
their defaults (``solver_projection_guard``, on by default since version 8, is set off: version 2
had none); with version 5's random-stream key (its two options not yet in
``Params.ADDED_OPTIONS``) 86 of the 98 arrays differ. The recorded ``relax_residual`` may differ in
the last bit: since model version 6 its norms are summed by index-order loops, not np.sum."""

from pathlib import Path

import numpy as np

from ecmfate import protocols
from ecmfate.params import Params

DATA = Path(__file__).parent / "data" / "projected_gradient_v2_protocol.npz"


def reference_params() -> Params:
    return Params(chi_l=0.35, nu_d=0.1, domain_area=144.0, n_fibers=177, N_omega=144, n_cells_target=21,
                  t_homeostasis=2.0, t_reconstruction=1.0, nu_f=2.0, P_f=0.5, solver_method="projected_gradient")


def reference_protocol() -> dict[str, np.ndarray]:
    p = reference_params()
    if "solver_projection_guard" in Params.names():  # not at c4328c0
        # version 2 had no guard; on since model version 8, it acts only in this method's recorded
        # residual, where a cluster's factor keeps a round-off pivot (this protocol has none: with it on,
        # every array is the same)
        p = p.replace(solver_projection_guard=False)
    h = protocols.homeostasis(p, 3)
    pre, inj = protocols.injure(h.snapshots[-1], p)
    r = protocols.reconstruct(pre, inj, p, 3)
    out = {}
    for tag, run in (("homeostasis", h), ("reconstruction", r)):
        for k, v in run.timeseries.items():
            out[f"{tag}/timeseries/{k}"] = np.asarray(v)
        for i, s in enumerate(run.snapshots):
            for a in ("X", "R", "Y", "theta", "pairs", "ell"):
                out[f"{tag}/snapshot{i}/{a}"] = np.asarray(getattr(s, a))
    return out


def write_reference(path: Path = DATA) -> None:
    np.savez_compressed(path, **reference_protocol())


def test_projected_gradient_reproduces_model_version_2_bit_for_bit():
    ref = np.load(DATA)
    now = reference_protocol()
    assert sorted(now) == sorted(ref.files)
    for k in ref.files:
        a, b = now[k], ref[k]
        assert a.shape == b.shape, k
        if k.endswith("/relax_residual"):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-15, err_msg=k)
        else:
            assert np.array_equal(a, b, equal_nan=True), k
