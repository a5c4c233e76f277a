"""Struct-of-arrays tissue state in the periodic square Omega = [-x_max, x_max)^2.

A :class:`Tissue` holds plain NumPy arrays (no per-agent objects):

* cells: centres ``X`` (n, 2), radii ``R`` (n,), growth noise ``eta`` (n,) drawn at birth;
* fibre elements: centres ``Y`` (m, 2), angles ``theta`` (m,) in [-pi/2, pi/2) (nematic),
  ``is_new`` (m,) (inseminated after the injury), ``W_cell`` (m,) the cell-fibre strength
  W~_k in force;
* links: ``pairs`` (l, 2) int64 with k < m, and ``ell`` (l, 2) the attachment abscissae
  (ell_km, ell_mk): the cross-link sits at Y_k + ell_km omega_k = Y_m + ell_mk omega_m
  (the paper's constraint Psi_km = 0);
* injury-signalling particles: ``Z`` (s, 2).

Kernels elsewhere take these arrays and return new ones (state in, state out); the methods
here are the book-keeping that keeps the arrays consistent (re-indexing links when fibres
are removed, flipping ``ell`` when an angle is wrapped by pi).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["Tissue", "PHASES", "wrap_positions", "wrap_positions_reference", "wrap_angles", "wrap_angles_reference",
           "minimal_image"]

PHASES = ("initial", "homeostasis", "injured", "reconstruction")


@njit(cache=True)
def _wrap_kernel(p, L, out):
    """Wrap the flat array p into out (same length)."""
    half = 0.5 * L
    for i in range(p.shape[0]):
        x = p[i]
        if x < -half or x >= half:
            x = x - L * np.floor((x + half) / L)
            if x >= half:  # rounding can land on +L/2; fold it back
                x -= L
        out[i] = x


def wrap_positions(P: np.ndarray, box_length: float) -> np.ndarray:
    """Map positions into [-L/2, L/2) (a new array; coordinates already inside are kept
    exactly, so wrapping twice changes nothing). numba kernel; twin :func:`wrap_positions_reference`."""
    P = np.ascontiguousarray(P, np.float64)
    out = np.empty(P.shape)
    if P.size:
        _wrap_kernel(P.reshape(-1), float(box_length), out.reshape(-1))
    return out


def wrap_positions_reference(P: np.ndarray, box_length: float) -> np.ndarray:
    """Slow, obvious NumPy twin of :func:`wrap_positions`."""
    P = np.asarray(P, np.float64)
    L = float(box_length)
    half = 0.5 * L
    out = P - L * np.floor((P + half) / L)
    out[out >= half] -= L
    return np.where((P >= -half) & (P < half), P, out)


def minimal_image(d: np.ndarray, box_length: float) -> np.ndarray:
    """Minimal-image convention for difference vectors in the periodic box."""
    return d - box_length * np.round(d / box_length)


@njit(cache=True)
def _wrap_angles_kernel(theta, wrapped, flipped):
    """The loop of :func:`wrap_angles_reference`, element by element (the same operations).
    Returns False, at once, on a non-finite angle (left to the reference's NumPy semantics)."""
    half_pi = 0.5 * np.pi
    for k in range(theta.shape[0]):
        if not np.isfinite(theta[k]):
            return False
        n = np.floor((theta[k] + half_pi) / np.pi)
        w = theta[k] - n * np.pi
        if w >= half_pi:
            w -= np.pi
            n += 1
        if w < -half_pi:
            w += np.pi
            n -= 1
        wrapped[k] = w
        flipped[k] = (np.int64(n) % 2) != 0
    return True


def wrap_angles(theta: np.ndarray):
    """Wrap angles into [-pi/2, pi/2). Returns (wrapped, flipped) with flipped[k] True
    where theta_k moved by an odd multiple of pi, i.e. where omega_k changed sign. numba kernel;
    twin :func:`wrap_angles_reference` (the same numbers, bit for bit)."""
    theta = np.ascontiguousarray(theta, np.float64)
    wrapped = np.empty(theta.shape)
    flipped = np.empty(theta.shape, np.bool_)
    if not _wrap_angles_kernel(theta.reshape(-1), wrapped.reshape(-1), flipped.reshape(-1)):
        return wrap_angles_reference(theta)
    return wrapped, flipped


def wrap_angles_reference(theta: np.ndarray):
    """Slow, obvious NumPy twin of :func:`wrap_angles`."""
    n = np.floor((theta + 0.5 * np.pi) / np.pi)
    wrapped = theta - n * np.pi
    # guard the upper end against rounding
    hi = wrapped >= 0.5 * np.pi
    wrapped[hi] -= np.pi
    n[hi] += 1
    lo = wrapped < -0.5 * np.pi
    wrapped[lo] += np.pi
    n[lo] -= 1
    flipped = (n.astype(np.int64) % 2) != 0
    return wrapped, flipped


def _f2(a, n=0):
    return np.zeros((n, 2), dtype=np.float64) if a is None else np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 2)


def _f1(a, n=0, dtype=np.float64):
    return np.zeros(n, dtype=dtype) if a is None else np.ascontiguousarray(a, dtype=dtype).reshape(-1)


@dataclass
class Tissue:
    """The tissue at one instant. See the module docstring for the meaning of each array."""

    box_length: float
    X: np.ndarray = None
    R: np.ndarray = None
    eta: np.ndarray = None
    Y: np.ndarray = None
    theta: np.ndarray = None
    is_new: np.ndarray = None
    W_cell: np.ndarray = None
    pairs: np.ndarray = None
    ell: np.ndarray = None
    Z: np.ndarray = None
    t: float = 0.0
    phase: str = "initial"

    def __post_init__(self):
        self.box_length = float(self.box_length)
        self.X = _f2(self.X)
        n = len(self.X)
        self.R = _f1(self.R, n)
        self.eta = _f1(self.eta, n)
        self.Y = _f2(self.Y)
        m = len(self.Y)
        self.theta = _f1(self.theta, m)
        self.is_new = _f1(self.is_new, m, bool)
        self.W_cell = _f1(self.W_cell, m)
        self.pairs = (np.zeros((0, 2), np.int64) if self.pairs is None
                      else np.ascontiguousarray(self.pairs, np.int64).reshape(-1, 2))
        self.ell = _f2(self.ell)
        self.Z = _f2(self.Z)
        if self.phase not in PHASES:
            raise ValueError(f"unknown phase {self.phase!r}; expected one of {PHASES}")
        self.check_shapes()

    # ---------------------------------------------------------------- sizes
    @property
    def n_cells(self) -> int:
        return len(self.X)

    @property
    def n_fibers(self) -> int:
        return len(self.Y)

    @property
    def n_links(self) -> int:
        return len(self.pairs)

    @property
    def n_signals(self) -> int:
        return len(self.Z)

    @property
    def x_max(self) -> float:
        return 0.5 * self.box_length

    def check_shapes(self) -> None:
        n, m, ll = self.n_cells, self.n_fibers, self.n_links
        for name, arr, size in (("R", self.R, n), ("eta", self.eta, n), ("theta", self.theta, m),
                                ("is_new", self.is_new, m), ("W_cell", self.W_cell, m), ("ell", self.ell, ll)):
            if len(arr) != size:
                raise ValueError(f"tissue array {name!r} has length {len(arr)}, expected {size}")
        if ll:
            if self.pairs.min() < 0 or self.pairs.max() >= m:
                raise ValueError("link pairs refer to fibres that do not exist")
            if np.any(self.pairs[:, 0] >= self.pairs[:, 1]):
                raise ValueError("link pairs must satisfy k < m")

    def copy(self) -> "Tissue":
        return Tissue(
            box_length=self.box_length, X=self.X.copy(), R=self.R.copy(), eta=self.eta.copy(),
            Y=self.Y.copy(), theta=self.theta.copy(), is_new=self.is_new.copy(), W_cell=self.W_cell.copy(),
            pairs=self.pairs.copy(), ell=self.ell.copy(), Z=self.Z.copy(), t=self.t, phase=self.phase,
        )

    def with_phase(self, phase: str, t: float | None = None) -> "Tissue":
        out = self.copy()
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}")
        out.phase = phase
        if t is not None:
            out.t = float(t)
        return out

    # --------------------------------------------------------------- geometry
    def omega(self) -> np.ndarray:
        """Unit direction omega(theta_k) = (cos theta_k, sin theta_k) of every fibre."""
        return np.stack([np.cos(self.theta), np.sin(self.theta)], axis=1)

    def link_points(self) -> np.ndarray:
        """Attachment points Y_k + ell_km omega_k of every link (wrapped into Omega)."""
        if not self.n_links:
            return np.zeros((0, 2))
        k = self.pairs[:, 0]
        w = np.stack([np.cos(self.theta[k]), np.sin(self.theta[k])], axis=1)
        return wrap_positions(self.Y[k] + self.ell[:, :1] * w, self.box_length)

    def link_errors(self) -> np.ndarray:
        """|Psi_km| = |Y_k + ell_km omega_k - Y_m - ell_mk omega_m| (minimal image) per link."""
        if not self.n_links:
            return np.zeros(0)
        k, m = self.pairs[:, 0], self.pairs[:, 1]
        wk = np.stack([np.cos(self.theta[k]), np.sin(self.theta[k])], axis=1)
        wm = np.stack([np.cos(self.theta[m]), np.sin(self.theta[m])], axis=1)
        d = minimal_image(self.Y[k] - self.Y[m], self.box_length)
        psi = d + self.ell[:, :1] * wk - self.ell[:, 1:] * wm
        return np.hypot(psi[:, 0], psi[:, 1])

    def links_per_fiber(self) -> np.ndarray:
        """N_{k,l}: number of links of each fibre."""
        return np.bincount(self.pairs.ravel(), minlength=self.n_fibers).astype(np.int64)

    # ------------------------------------------------------------ invariants
    def canonicalise(self) -> "Tissue":
        """Wrap positions into Omega and angles into [-pi/2, pi/2) in place.

        When theta_k is shifted by an odd multiple of pi, omega_k changes sign, so every
        attachment abscissa of fibre k is negated to keep Y_k + ell omega_k fixed
        (model-notes sec. 2, "implementation trap")."""
        self.X = wrap_positions(self.X, self.box_length)
        self.Y = wrap_positions(self.Y, self.box_length)
        self.Z = wrap_positions(self.Z, self.box_length)
        self.theta, flipped = wrap_angles(self.theta)
        if self.n_links and flipped.any():
            self.ell[:, 0] = np.where(flipped[self.pairs[:, 0]], -self.ell[:, 0], self.ell[:, 0])
            self.ell[:, 1] = np.where(flipped[self.pairs[:, 1]], -self.ell[:, 1], self.ell[:, 1])
        return self

    # ----------------------------------------------------------- add / remove
    def add_cells(self, X, R, eta) -> None:
        self.X = np.concatenate([self.X, _f2(X)])
        self.R = np.concatenate([self.R, _f1(R)])
        self.eta = np.concatenate([self.eta, _f1(eta)])

    def remove_cells(self, remove: np.ndarray) -> None:
        keep = ~np.asarray(remove, bool)
        self.X, self.R, self.eta = self.X[keep], self.R[keep], self.eta[keep]

    def add_fibers(self, Y, theta, is_new=True, W_cell=None) -> np.ndarray:
        """Append fibres; returns their indices."""
        Y = _f2(Y)
        start = self.n_fibers
        self.Y = np.concatenate([self.Y, Y])
        self.theta = np.concatenate([self.theta, _f1(theta)])
        self.is_new = np.concatenate([self.is_new, np.full(len(Y), bool(is_new))])
        Wc = np.full(len(Y), np.nan) if W_cell is None else _f1(W_cell)
        if W_cell is None and start:
            Wc[:] = np.nanmin(self.W_cell) if np.isfinite(self.W_cell).any() else np.nan
        self.W_cell = np.concatenate([self.W_cell, Wc])
        return np.arange(start, self.n_fibers)

    def add_links(self, pairs, ell) -> None:
        """Append links; each (k, m) is stored with k < m (ell columns swapped to match)."""
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2).copy()
        ell = _f2(ell).copy()
        swap = pairs[:, 0] > pairs[:, 1]
        pairs[swap] = pairs[swap][:, ::-1]
        ell[swap] = ell[swap][:, ::-1]
        if np.any(pairs[:, 0] == pairs[:, 1]):
            raise ValueError("a fibre cannot be linked to itself")
        self.pairs = np.concatenate([self.pairs, pairs])
        self.ell = np.concatenate([self.ell, ell])

    def remove_links(self, remove: np.ndarray) -> None:
        keep = ~np.asarray(remove, bool)
        self.pairs, self.ell = self.pairs[keep], self.ell[keep]

    def remove_fibers(self, remove: np.ndarray) -> None:
        """Remove fibres and every link touching them; re-index the remaining links."""
        remove = np.asarray(remove, bool)
        keep = ~remove
        new_index = np.cumsum(keep) - 1
        if self.n_links:
            lk = keep[self.pairs[:, 0]] & keep[self.pairs[:, 1]]
            self.pairs = new_index[self.pairs[lk]].astype(np.int64)
            self.ell = self.ell[lk]
        self.Y, self.theta = self.Y[keep], self.theta[keep]
        self.is_new, self.W_cell = self.is_new[keep], self.W_cell[keep]

    def add_signals(self, Z) -> None:
        self.Z = np.concatenate([self.Z, _f2(Z)])

    def remove_signals(self, remove: np.ndarray) -> None:
        self.Z = self.Z[~np.asarray(remove, bool)]

    # ------------------------------------------------------------- compare
    def arrays(self) -> dict[str, np.ndarray]:
        return {"X": self.X, "R": self.R, "eta": self.eta, "Y": self.Y, "theta": self.theta,
                "is_new": self.is_new, "W_cell": self.W_cell, "pairs": self.pairs, "ell": self.ell, "Z": self.Z}

    def identical_to(self, other: "Tissue") -> bool:
        """Bit-for-bit equality of every array and of t, phase and the box."""
        if (self.box_length, self.t, self.phase) != (other.box_length, other.t, other.phase):
            return False
        a, b = self.arrays(), other.arrays()
        return all(a[k].shape == b[k].shape and np.array_equal(a[k], b[k], equal_nan=(a[k].dtype.kind == "f"))
                   for k in a)
