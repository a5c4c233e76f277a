"""The default minimiser's growth steps timed on two or more git revisions, interleaved (issue 12).

    python benchmarks/bench_revisions.py REV [REV ...] [--rounds 4] [--repeats 10] [--steps 10]

On a shared machine the wall time of one step moves by 10-40 % from minute to minute, more than a
code change of a few per cent. This script measures each revision in turn, round after round
(A B A B ...), each in its own process on its own checkout (``git worktree`` under
benchmarks/out/revisions/, its own numba cache), so that every revision sees the same stretches
of noise; per round and revision it reports the median ms per step of the homeostasis and the
reconstruction growth paths of ``bench_minimiser.py`` (the same states, from its cache
benchmarks/out/minimiser_states.pkl: 10 growth steps R^3 += 7e-4 with the default minimiser,
lists and warm start carried, each step's time the best of ``--repeats`` runs, the first step
left out), the iterations of each path (which must agree between revisions that claim the same
numbers), and, over the rounds, each revision's best and median round and its ratio to the
first revision. ``WORKTREE`` stands for the working tree as it is (uncommitted changes
included). The revisions must share MODEL_VERSION (the cached states are keyed by it).

Writes benchmarks/out/revisions.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "out"

CHILD = r"""
import json, os, pickle, sys
sys.path.insert(0, os.environ["BENCH_DIR"])
import numpy as np
import bench_minimiser as bm
from ecmfate import MODEL_VERSION, mechanics
p = bm.base_params()
got = pickle.load(open(os.environ["STATES"], "rb"))
if got["key"][0] != MODEL_VERSION:
    raise SystemExit(f"the cached states are of model version {got['key'][0]}, this revision is {MODEL_VERSION}")
q = p.replace(solver_residual_rtol=0.01)
prep = p.replace(solver_residual_rtol=1e-3, solver_max_iter=5000)
out = {}
for name in ("homeostasis", "reconstruction"):
    s0 = mechanics.relax(got["states"][name][-1], prep)[0]
    times, path = bm.timed_path(mechanics.relax(s0, q)[0], q, int(os.environ["STEPS"]), int(os.environ["REPEATS"]))
    out[name] = [1e3 * float(np.median(times[1:])), [r[2].iterations for r in path]]
print("RESULT " + json.dumps(out))
"""


def checkout(rev: str) -> tuple[str, Path]:
    """(label, source root) of a revision: a detached worktree under benchmarks/out/revisions/."""
    if rev == "WORKTREE":
        return "working tree", ROOT
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    wt = OUT / "revisions" / sha
    if not (wt / "src" / "ecmfate").is_dir():
        subprocess.run(["git", "worktree", "add", "--force", "--detach", str(wt), sha], cwd=ROOT, check=True,
                       capture_output=True)
    return f"{rev} ({sha})" if rev != sha else sha, wt


def run_one(src: Path, steps: int, repeats: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src / "src"), "NUMBA_CACHE_DIR": str(src / ".numba_cache"),
           "BENCH_DIR": str(ROOT / "benchmarks"), "STATES": str(OUT / "minimiser_states.pkl"),
           "STEPS": str(steps), "REPEATS": str(repeats), "NUMBA_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{src}: the benchmark child failed:\n{res.stderr[-3000:]}")
    line = [x for x in res.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("revs", nargs="+", help="git revisions (WORKTREE: the working tree as it is)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=10, help="runs of each growth path; a step's time is its best")
    ap.add_argument("--steps", type=int, default=10)
    a = ap.parse_args(argv)
    if not (OUT / "minimiser_states.pkl").exists():
        raise SystemExit("benchmarks/out/minimiser_states.pkl is missing: run benchmarks/bench_minimiser.py once")
    revs = [checkout(r) for r in a.revs]
    for _, src in revs:  # compile (and cache) each revision's kernels outside the timed rounds
        run_one(src, 2, 1)
    rows = {label: [] for label, _ in revs}
    its = {}
    for k in range(a.rounds):
        for label, src in revs:
            r = run_one(src, a.steps, a.repeats)
            rows[label].append(r)
            its.setdefault(label, {n: v[1] for n, v in r.items()})
            print(f"round {k + 1} {label}: homeostasis {r['homeostasis'][0]:.2f} ms, "
                  f"reconstruction {r['reconstruction'][0]:.2f} ms", flush=True)
    first = revs[0][0]
    text = ["# Growth steps on several revisions, interleaved", "",
            f"{a.rounds} rounds, each path {a.steps} steps, each step the best of {a.repeats} runs; "
            "ms per step: the median over a path's steps (the first left out).", "",
            "| revision | state | ms per step, round by round | best round | median round | "
            f"best / {first}'s best | iterations per step |", "|---|---|---|---|---|---|---|"]
    for name in ("homeostasis", "reconstruction"):
        base = min(r[name][0] for r in rows[first])
        for label, _ in revs:
            v = [r[name][0] for r in rows[label]]
            text.append(f"| {label} | {name} | {' '.join(f'{x:.2f}' for x in v)} | {min(v):.2f} | "
                        f"{statistics.median(v):.2f} | {min(v) / base:.3f} | {its[label][name]} |")
    same = len({json.dumps(v) for v in its.values()}) == 1
    text += ["", "The revisions take the same iterations on every step." if same else
             "**The revisions take different iterations**: they do not compute the same numbers."]
    OUT.mkdir(exist_ok=True)
    (OUT / "revisions.md").write_text("\n".join(text) + "\n")
    print("\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
