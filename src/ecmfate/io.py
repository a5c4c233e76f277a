"""Self-describing HDF5 files (h5py), written atomically.

Layout (format ``ecmfate-tissue/1``)::

    /  attrs: format, ecmfate_version, params (JSON of every parameter used),
              provenance (JSON: git commit, python/numpy/numba/h5py versions, command line, seed, ...)
    /snapshots/00000, 00001, ...  attrs: t (t_ref), phase ("initial"|"homeostasis"|"injured"|"reconstruction")
         cells/X (n,2) f8   cells/R (n,) f8   cells/eta (n,) f8 (growth noise drawn at birth)
         fibers/Y (m,2) f8  fibers/theta (m,) f8  fibers/is_new (m,) bool  fibers/W_cell (m,) f8
         links/pairs (l,2) i8   links/ell (l,2) f8
         signals/Z (s,2) f8
    /timeseries/<name>  1-D datasets of equal length: t, n_cells, n_fibers, n_links, n_signals,
         energy, max_overlap, max_link_error, relax_iterations (and possibly more)

A file is built in memory (HDF5 core driver), written to a temporary name in the target
folder (``.<name>.<pid>@<host>.tmp``, :func:`temp_path`: the one scheme of every atomic writer of
ecmfate, figures and tables included) and renamed into place once complete, so an interrupted
job never leaves a file that looks finished; a temporary file left by a process killed in the
milliseconds of that write is removed by the next write to the same target (or the next
:func:`check_writable`) on the same host once its process is gone. Datasets are written without
HDF5 timestamps, so the same run gives the same dataset bytes, and with a Fletcher32 checksum
(chunked), so a byte changed later in their data is refused when read.

Every reader raises :class:`FileFormatError` (one line naming the file) for a missing, empty,
truncated or damaged file, data that fails its checksum, another format, a newer format version, or a missing group,
dataset or attribute.
"""

from __future__ import annotations

import json
import os
import platform
import re
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Mapping, NamedTuple

import numpy as np

from .params import ParameterError, Params
from .state import PHASES, Tissue

__all__ = [
    "FORMAT", "FileFormatError", "Run", "write_run", "read_run", "read_params", "read_snapshot",
    "snapshot_count", "provenance", "check_writable", "write_bytes_atomic", "TIMESERIES_COLUMNS",
    "temp_path", "parse_temp_name", "is_temp_name", "sweep_stale_temps", "TempName", "TEMP_KINDS",
]

FORMAT_NAME = "ecmfate-tissue"
FORMAT_VERSION = 1
FORMAT = f"{FORMAT_NAME}/{FORMAT_VERSION}"
TIMESERIES_COLUMNS = ("t", "n_cells", "n_fibers", "n_links", "n_signals", "energy", "max_overlap",
                      "max_link_error", "relax_iterations")

_SNAPSHOT_LAYOUT = {
    "cells/X": ("X", 2), "cells/R": ("R", 1), "cells/eta": ("eta", 1),
    "fibers/Y": ("Y", 2), "fibers/theta": ("theta", 1), "fibers/is_new": ("is_new", 1), "fibers/W_cell": ("W_cell", 1),
    "links/pairs": ("pairs", 2), "links/ell": ("ell", 2),
    "signals/Z": ("Z", 2),
}
_OPTIONAL = {"cells/eta"}


class FileFormatError(ValueError):
    """A file that is missing, unreadable, not HDF5, or not in the expected layout."""


@dataclass
class Run:
    """Everything one file holds."""

    params: Params
    snapshots: list[Tissue] = field(default_factory=list)
    timeseries: dict[str, np.ndarray] = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    version: str = ""


# ------------------------------------------------------------------ provenance
def _git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if out.returncode != 0:
            return "unknown"
        commit = out.stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
        return commit + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _command(argv) -> list[str]:
    """The command line as typed: the program as ``ecmfate`` however it was started (the console
    script or ``python -m ecmfate``, whose argv[0] is the path of the installed __main__.py), so that
    the same command in two checkouts or environments records the same line."""
    argv = [str(a) for a in argv]
    if argv:
        prog = Path(argv[0])
        if prog.name == "ecmfate" or (prog.name == "__main__.py" and prog.parent.name == "ecmfate"):
            argv[0] = "ecmfate"
    return argv


def provenance(seed=None, command: Iterable[str] | None = None, **extra) -> dict:
    """Provenance record stored with every file (the ``created`` timestamp is the only
    entry that differs between two identical runs in the same environment; ``numba_threads``
    records the thread count the run had)."""
    import h5py
    import numba

    from . import MODEL_VERSION, __version__

    rec = {
        "ecmfate_version": __version__,
        "model_version": MODEL_VERSION,
        "git_commit": _git_commit(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "h5py": h5py.__version__,
        "platform": platform.platform(),
        "numba_threads": numba.get_num_threads(),  # NUMBA_NUM_THREADS of the run
        "command": _command(sys.argv if command is None else command),
        "seed": seed,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    rec.update(extra)
    return rec


# ---------------------------------------------------------------------- write
def _host() -> str:
    return socket.gethostname().replace("/", "_") or "localhost"


#: the kinds of temporary file: "tmp" (a file being written), "probe" (check_writable's test file)
TEMP_KINDS = ("tmp", "probe")
_TEMP_RE = re.compile(r"^\.(?P<target>.+)\.(?P<pid>[0-9]+)@(?P<host>[^@/]+?)\.(?P<kind>tmp|probe)"
                      r"(?:\.(?P<ext>[A-Za-z0-9]{1,8}))?$")


class TempName(NamedTuple):
    """What the name of a temporary file says: the target's file name, the writer's pid and host."""

    target: str
    pid: int
    host: str
    kind: str


def temp_path(path: str | os.PathLike, kind: str = "tmp", ext: str = "") -> Path:
    """The temporary name of every atomic writer of ecmfate (HDF5, CSV, text, figures, videos):
    ``.<name>.<pid>@<host>.<kind>`` next to ``path``, with ``.<ext>`` appended when given (for
    writers that infer the format from the extension, e.g. ffmpeg). The owner of a temporary file
    can be told from its name, so that one left by a killed process can be removed safely later
    (:func:`sweep_stale_temps`); :func:`parse_temp_name` reads such a name back."""
    path = Path(path)
    if kind not in TEMP_KINDS:
        raise ValueError(f"unknown temporary-file kind {kind!r}; expected one of {TEMP_KINDS}")
    ext = ext.lstrip(".")
    name = f".{path.name}.{os.getpid()}@{_host()}.{kind}" + (f".{ext}" if ext else "")
    if parse_temp_name(name) is None or parse_temp_name(name).target != path.name:
        raise ValueError(f"cannot make a temporary name for {str(path)!r} (extension {ext!r})")
    return path.with_name(name)


def parse_temp_name(name: str) -> TempName | None:
    """The :class:`TempName` of a name made by :func:`temp_path`, or None for any other name."""
    m = _TEMP_RE.match(os.path.basename(str(name)))
    if m is None:
        return None
    return TempName(m["target"], int(m["pid"]), m["host"], m["kind"])


def is_temp_name(name: str) -> bool:
    """True for a name made by :func:`temp_path` (any target, pid or host)."""
    return parse_temp_name(name) is not None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. EPERM: the process exists
        return True
    return True


def sweep_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of ``path`` (named by :func:`temp_path`, any kind or extension)
    whose writer, a process on this host, is gone (killed -9 while writing). Files of other
    hosts (shared file systems) and of live processes are left alone. Every atomic writer calls
    it before writing ``path``. Returns the removed paths."""
    path = Path(path)
    host = _host()
    removed = []
    try:
        entries = list(os.scandir(path.parent if str(path.parent) else "."))
    except OSError:
        return removed
    for entry in entries:
        owner = parse_temp_name(entry.name)
        if owner is None or owner.target != path.name or owner.host != host:
            continue
        if owner.pid != os.getpid() and not _pid_alive(owner.pid):
            try:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
            except OSError:
                pass
    return removed



def _describe_os_error(exc: OSError) -> str:
    return exc.strerror or exc.__class__.__name__


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early (before any simulation work) when ``path`` cannot be written: its folder
    cannot be created (a path component is a regular file, permissions), is read-only or is not
    a directory, or ``path`` itself is a directory. Also removes stale temporary files of
    ``path`` left by killed writers (see :func:`write_bytes_atomic`)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    for parent in [folder, *folder.parents]:
        if parent.exists() and not parent.is_dir():
            raise OSError(f"cannot create output folder {str(folder)!r}: {str(parent)!r} is a file, "
                          "not a directory")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot create output folder {str(folder)!r}: {_describe_os_error(exc)}") from None
    if not folder.is_dir():
        raise OSError(f"output folder {str(folder)!r} is not a directory")
    if path.is_dir():
        raise OSError(f"output path {str(path)!r} is a directory")
    sweep_stale_temps(path)
    probe = temp_path(path, "probe")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OSError(f"output folder {str(folder)!r} is not writable: {_describe_os_error(exc)}") from None
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same folder
    (``.<name>.<pid>@<host>.tmp``, fsynced) renamed into place; on any failure (disk full, ...)
    the temporary file is removed and ``path`` is untouched. Permissions: 0666 less the umask."""
    path = Path(path)
    sweep_stale_temps(path)
    tmp = temp_path(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise OSError(f"cannot write {str(path)!r}: {_describe_os_error(exc)}") from None
        raise
    return path


def _write_snapshot(group, tissue: Tissue) -> None:
    group.attrs["t"] = float(tissue.t)
    group.attrs["phase"] = tissue.phase
    arrays = tissue.arrays()
    for key, (attr, _) in _SNAPSHOT_LAYOUT.items():
        group.create_dataset(key, data=arrays[attr], track_times=False, fletcher32=True)


def _hdf5_image(params: Params, snapshots: Iterable[Tissue], timeseries: Mapping[str, np.ndarray],
                prov: Mapping | None) -> bytes:
    """The bytes of a complete file, built in memory (nothing touches the disk)."""
    import h5py

    from . import __version__

    # the name only labels the in-memory file; backing_store=False never writes it
    with h5py.File(f"ecmfate-{os.getpid()}-{id(timeseries)}.h5", "w", driver="core", backing_store=False,
                   track_order=True) as f:
        f.attrs["format"] = FORMAT
        f.attrs["ecmfate_version"] = __version__
        f.attrs["params"] = params.to_json()
        f.attrs["provenance"] = json.dumps(dict(prov or provenance()), sort_keys=True, default=str)
        snaps = f.create_group("snapshots", track_order=True)
        for i, tissue in enumerate(snapshots):
            _write_snapshot(snaps.create_group(f"{i:05d}"), tissue)
        ts = f.create_group("timeseries", track_order=True)
        for name, values in timeseries.items():
            ts.create_dataset(name, data=np.asarray(values), track_times=False, fletcher32=True)
        f.flush()
        return f.id.get_file_image()


def write_run(path, params: Params, snapshots: Iterable[Tissue], timeseries: Mapping[str, np.ndarray] | None = None,
              prov: Mapping | None = None) -> Path:
    """Write a complete file atomically: built in memory, then written to a temporary file in the
    same folder and renamed into place (:func:`write_bytes_atomic`); a failure at any point
    leaves neither ``path`` nor a temporary file."""
    path = check_writable(path)
    timeseries = dict(timeseries or {})
    lengths = {k: len(np.asarray(v)) for k, v in timeseries.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"time series have unequal lengths: {lengths}")
    return write_bytes_atomic(path, _hdf5_image(params, snapshots, timeseries, prov))


# ----------------------------------------------------------------------- read
#: what h5py and the array constructors raise on damaged content (truncated data, a group where a
#: dataset should be, wrong shapes or types); readers turn them into one-line FileFormatErrors
_DAMAGE = (OSError, KeyError, TypeError, ValueError, AttributeError, RuntimeError, IndexError)


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text and text[0] else exc.__class__.__name__


def _text_attr(obj, name, default=None):
    v = obj.attrs.get(name, default)
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    return v


def _open(path):
    import h5py

    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such file")
    if path.is_dir():
        raise FileFormatError(f"{path}: is a directory, not an ecmfate file")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read ({_describe_os_error(exc)})") from None
    if size == 0:
        raise FileFormatError(f"{path}: empty file")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise FileFormatError(f"{path}: not a readable HDF5 file (truncated, or another format)") from None
    try:
        fmt = _text_attr(f, "format")
        if fmt is None:
            raise FileFormatError(f"{path}: not an ecmfate file (no 'format' attribute)")
        name, _, ver = str(fmt).partition("/")
        if name != FORMAT_NAME or not ver.isdigit():
            raise FileFormatError(f"{path}: unknown format {fmt!r}, expected {FORMAT!r}")
        if int(ver) > FORMAT_VERSION:
            raise FileFormatError(f"{path}: written in format {fmt!r}, newer than this ecmfate reads ({FORMAT!r}); "
                                  "upgrade ecmfate")
        if int(ver) < FORMAT_VERSION:
            raise FileFormatError(f"{path}: old format {fmt!r}; this ecmfate reads {FORMAT!r}")
        for grp in ("snapshots", "timeseries"):
            if grp not in f:
                raise FileFormatError(f"{path}: missing group '/{grp}'")
            if not isinstance(f[grp], h5py.Group):
                raise FileFormatError(f"{path}: '/{grp}' is not a group")
    except FileFormatError:
        f.close()
        raise
    except _DAMAGE as exc:
        f.close()
        raise FileFormatError(f"{path}: damaged HDF5 file: {_short(exc)}") from None
    except BaseException:
        f.close()
        raise
    return f


def _params_from(f, path) -> Params:
    raw = _text_attr(f, "params")
    if raw is None:
        raise FileFormatError(f"{path}: missing attribute 'params'")
    try:
        return Params.from_json(str(raw))
    except ParameterError as exc:
        raise FileFormatError(f"{path}: {exc}") from None


def _dataset_values(ds, what: str, path) -> np.ndarray:
    """The values of a dataset; a Fletcher32 checksum mismatch (bytes changed after writing)
    or other unreadable data is a one-line FileFormatError naming the file and the dataset."""
    try:
        return ds[()]
    except OSError as exc:
        text = _short(exc)
        low = text.lower()
        # HDF5 reports a Fletcher32 mismatch as a failure of the filter (the only filter ecmfate uses)
        if "checksum" in low or "fletcher" in low or ("filter" in low and ds.fletcher32):
            raise FileFormatError(f"{path}: corrupted data in {what} (checksum mismatch: the file was changed "
                                  "after it was written)") from None
        raise FileFormatError(f"{path}: damaged HDF5 file: {what} unreadable: {text}") from None


def _read_snapshot(group, name, box_length, path) -> Tissue:
    import h5py

    if not isinstance(group, h5py.Group):
        raise FileFormatError(f"{path}: snapshot {name} is not a group")
    kw = {}
    for key, (attr, _) in _SNAPSHOT_LAYOUT.items():
        if key not in group:
            if key in _OPTIONAL:
                continue
            raise FileFormatError(f"{path}: snapshot {name} lacks dataset '{key}'")
        if not isinstance(group[key], h5py.Dataset):
            raise FileFormatError(f"{path}: snapshot {name}: '{key}' is not a dataset")
        kw[attr] = _dataset_values(group[key], f"snapshot {name}, dataset '{key}'", path)
    phase = _text_attr(group, "phase", "")
    if phase not in PHASES:
        raise FileFormatError(f"{path}: snapshot {name} has unknown phase {phase!r}")
    if "t" not in group.attrs:
        raise FileFormatError(f"{path}: snapshot {name} lacks attribute 't'")
    try:
        return Tissue(box_length=box_length, t=float(group.attrs["t"]), phase=phase, **kw)
    except (ValueError, TypeError) as exc:
        raise FileFormatError(f"{path}: snapshot {name} is inconsistent: {_short(exc)}") from None


def _reading(path):
    """Context manager: an open, checked file; damage found while reading becomes a FileFormatError."""
    from contextlib import contextmanager

    @contextmanager
    def cm():
        with _open(path) as f:
            try:
                yield f
            except FileFormatError:
                raise
            except _DAMAGE as exc:
                raise FileFormatError(f"{path}: damaged HDF5 file: {_short(exc)}") from None

    return cm()


def read_params(path) -> Params:
    with _reading(path) as f:
        return _params_from(f, path)


def snapshot_count(path) -> int:
    with _reading(path) as f:
        return len(f["snapshots"])


def read_snapshot(path, index: int = -1) -> tuple[Tissue, Params]:
    """One snapshot (default: the last) and the file's parameters."""
    with _reading(path) as f:
        params = _params_from(f, path)
        names = sorted(f["snapshots"])
        if not names:
            raise FileFormatError(f"{path}: the file holds no snapshots")
        try:
            name = names[index]
        except IndexError:
            raise FileFormatError(f"{path}: no snapshot {index} (the file has {len(names)})") from None
        return _read_snapshot(f["snapshots"][name], name, params.box_length, path), params


def read_run(path) -> Run:
    """Read a whole file (all snapshots and time series)."""
    import h5py

    with _reading(path) as f:
        params = _params_from(f, path)
        snaps = [_read_snapshot(f["snapshots"][n], n, params.box_length, path) for n in sorted(f["snapshots"])]
        ts = {}
        for name in f["timeseries"]:
            obj = f["timeseries"][name]
            if not isinstance(obj, h5py.Dataset) or obj.ndim != 1:
                raise FileFormatError(f"{path}: time series '{name}' is not a 1-D dataset")
            ts[name] = _dataset_values(obj, f"time series '{name}'", path)
        try:
            prov = json.loads(_text_attr(f, "provenance", "{}"))
        except (TypeError, json.JSONDecodeError):
            prov = {}
        if not isinstance(prov, dict):
            prov = {}
        version = str(_text_attr(f, "ecmfate_version", ""))
    lengths = {len(v) for v in ts.values()}
    if len(lengths) > 1:
        raise FileFormatError(f"{path}: time series have unequal lengths")
    return Run(params=params, snapshots=snaps, timeseries=ts, provenance=prov, version=version)
