"""Do lobules form before the injury? Homeostasis probes far beyond the calibration study (issue 14).

    python benchmarks/lobule_probe.py [--seed 1] [--tissue regular]

Runs the homeostasis (40 t_ref, paper size, today's defaults) of one tissue with each override
below, including values far outside the paper's Table 1 (W~, W0/W1, N_f), to test whether *any*
mechanical setting of this implementation makes compact clusters of cells: lobules would show as
E < 1 (some cells of clusters with > 5 cells have 6 or more neighbours) and N_C near 10 clusters per
100 cells (the paper's normalisation E0 = 0.6, N_C0 = 10, docs/model.md §6.5). Prints a markdown
table of the whole-domain quantifiers at the end of each homeostasis (about 4-9 s per probe on one
core). This is a diagnostic, not a calibration: the out-of-range probes are not candidate defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # one core: NumPy's BLAS too
    os.environ.setdefault(_v, "1")

import yaml  # noqa: E402

from ecmfate import protocols, quantifiers  # noqa: E402
from ecmfate.params import Params  # noqa: E402

#: the tissue types (chi_l, nu_d) of the paper grid, read from the grid's own config
TISSUES = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())["tissues"]

PROBES = [  # (label, overrides)
    ("defaults", {}),
    ("pair sums as written (ordered)", {"pair_count": "ordered"}),
    ("no fibre-fibre repulsion", {"W_ff": 0.0}),
    ("fibre-fibre repulsion x3", {"W_ff": 15.0}),
    ("cell-fibre repulsion x3", {"W0": 30.0, "W1": 45.0}),
    ("cell-fibre repulsion / 3", {"W0": 10.0 / 3, "W1": 5.0}),
    ("no bending stiffness", {"c1": 0.0}),
    ("bending stiffness x20", {"c1": 100.0}),
    ("unlinked initial network", {"initial_link_fraction": 0.0}),
    ("initial network 90 % linked", {"initial_link_fraction": 0.9}),
    ("half the fibres", {"n_fibers": 800}),
    ("1.5x the fibres", {"n_fibers": 2400}),
    ("cells seeded at t = 0, ordered sums", {"homeostasis_start": "seeded", "pair_count": "ordered"}),
    ("homeostasis 150 t_ref", {"t_homeostasis": 150.0}),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tissue", choices=sorted(TISSUES), default="regular")
    a = ap.parse_args(argv)
    base = Params(**TISSUES[a.tissue])
    print(f"{a.tissue} tissue, seed {a.seed}, whole domain at the end of the homeostasis\n")
    print("| probe | overrides | cells | E | N_C | link fraction | A | s |")
    print("|---|---|---|---|---|---|---|---|")
    for label, over in PROBES:
        p = base.replace(**over)
        t0 = time.perf_counter()
        tissue = protocols.homeostasis(p, a.seed).snapshots[-1]
        q = quantifiers.quantify(tissue, p, region="domain")
        print(f"| {label} | `{json.dumps(over)}` | {q['n_cells']} | {q['E']:.2f} | {q['N_C']:.1f} | "
              f"{q['link_fraction']:.2f} | {q['A']:.3f} | {time.perf_counter() - t0:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
