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
the last bit: since model version 6 its norms are summed by index-order loops, not np.sum.

Bit for bit holds on one machine, not across machines: this chaotic protocol amplifies last-bit
differences of the platform (on an AMD EPYC with AVX2 and no AVX-512, c4328c0 itself writes a file
whose energy first differs from the stored one at the fifth step, by 1e-7, and 76 of the 98 arrays
differ). So each platform seen gets its own file, written at c4328c0 there as above (then renamed),
and the run must equal one of them in every array: ``projected_gradient_v2_protocol.npz`` (the
machine of a704857) and ``projected_gradient_v2_protocol_avx2.npz`` (AMD EPYC, AVX2, 2026-12-22;
HEAD equalled it in all 98 arrays there). A platform that matches neither fails and names its
differences from each: write its file at c4328c0 to add it."""

from pathlib import Path

import numpy as np

from ecmfate import protocols
from ecmfate.params import Params

DATA = Path(__file__).parent / "data" / "projected_gradient_v2_protocol.npz"
#: the version 2 protocol as written at c4328c0 on each platform seen (see the module docstring)
REFERENCES = sorted(DATA.parent.glob("projected_gradient_v2_protocol*.npz"))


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


def _differences(now: dict, ref) -> list[str]:
    """The arrays of ``now`` that differ from the reference file ``ref`` (relax_residual to 1e-15)."""
    bad = sorted(set(now) ^ set(ref.files))
    for k in ref.files:
        if k not in now:
            continue
        a, b = now[k], ref[k]
        if a.shape != b.shape:
            bad.append(k)
        elif k.endswith("/relax_residual"):
            if not np.allclose(a, b, rtol=0, atol=1e-15, equal_nan=True):
                bad.append(k)
        elif not np.array_equal(a, b, equal_nan=True):
            bad.append(k)
    return bad


def test_projected_gradient_reproduces_model_version_2_bit_for_bit():
    assert DATA in REFERENCES and len(REFERENCES) >= 2
    now = reference_protocol()
    diffs = {}
    for path in REFERENCES:
        ref = np.load(path)
        assert len(ref.files) == 98, path.name
        diffs[path.name] = _differences(now, ref)
        if not diffs[path.name]:
            return  # equal to version 2's output on this platform in every array
    raise AssertionError("equal to no recorded version 2 protocol: "
                         + "; ".join(f"{n}: {len(d)} arrays differ, first {d[:3]}" for n, d in diffs.items()))
