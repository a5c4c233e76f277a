"""Compare two ecmfate HDF5 files bit for bit (for refactorings that must change no number).

    python benchmarks/compare_runs.py A.h5 B.h5 [A2.h5 B2.h5 ...]

For each pair: every dataset must exist in both with the same dtype, shape and bytes (NaN
payloads and signed zeros included), and every attribute of a group or dataset (a snapshot's
``t`` and ``phase``) must be equal. Of the root attributes, ``provenance`` (git commit, time,
host) is left out, and ``params`` (the JSON of every parameter) is compared on the names that
both files hold: a name that only one of them holds (an option added or removed between the
two revisions) is listed, not counted as a difference. Prints one line per pair ("equal" or the
differences) and exits 0 when every pair is equal, 1 otherwise.
"""

from __future__ import annotations

import json
import sys

import h5py
import numpy as np

SKIPPED_ROOT_ATTRS = ("provenance",)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind in "OSU":  # strings (attributes)
        return bool(np.all(a == b))
    return a.tobytes() == b.tobytes()


def _objects(f: h5py.File) -> dict:
    out = {}
    f.visititems(lambda name, obj: out.__setitem__(name, obj))
    return out


def compare(path_a, path_b) -> tuple[list[str], list[str]]:
    """(differences, notes) between two files."""
    diffs, notes = [], []
    with h5py.File(path_a, "r") as fa, h5py.File(path_b, "r") as fb:
        for name in sorted(set(fa.attrs) | set(fb.attrs)):
            if name in SKIPPED_ROOT_ATTRS:
                continue
            if name not in fa.attrs or name not in fb.attrs:
                diffs.append(f"root attribute {name!r} only in {'A' if name in fa.attrs else 'B'}")
            elif name == "params":
                pa, pb = json.loads(fa.attrs[name]), json.loads(fb.attrs[name])
                for side, names in (("A", sorted(set(pa) - set(pb))), ("B", sorted(set(pb) - set(pa)))):
                    if names:
                        notes.append(f"parameters only in {side}: {', '.join(names)}")
                diffs += [f"parameter {k!r}: {pa[k]!r} != {pb[k]!r}" for k in sorted(set(pa) & set(pb))
                          if pa[k] != pb[k]]
            elif not _same(fa.attrs[name], fb.attrs[name]):
                diffs.append(f"root attribute {name!r} differs")
        oa, ob = _objects(fa), _objects(fb)
        for name in sorted(set(oa) ^ set(ob)):
            diffs.append(f"{name} only in {'A' if name in oa else 'B'}")
        n_data = 0
        for name in sorted(set(oa) & set(ob)):
            a, b = oa[name], ob[name]
            if isinstance(a, h5py.Dataset) != isinstance(b, h5py.Dataset):
                diffs.append(f"{name}: a dataset in one file, a group in the other")
                continue
            if isinstance(a, h5py.Dataset):
                n_data += 1
                if not _same(a[()], b[()]):
                    diffs.append(f"dataset {name} differs")
            for k in sorted(set(a.attrs) | set(b.attrs)):
                if k not in a.attrs or k not in b.attrs or not _same(a.attrs[k], b.attrs[k]):
                    diffs.append(f"attribute {k!r} of {name} differs")
        notes.insert(0, f"{n_data} datasets compared")
    return diffs, notes


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or len(args) % 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    ok = True
    for a, b in zip(args[::2], args[1::2]):
        diffs, notes = compare(a, b)
        ok = ok and not diffs
        print(f"{a} vs {b}: " + ("equal" if not diffs else f"{len(diffs)} difference(s)") + f" ({'; '.join(notes)})")
        for d in diffs[:50]:
            print(f"    {d}")
        if len(diffs) > 50:
            print(f"    ... and {len(diffs) - 50} more")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
