"""The three protocols of the paper: homeostasis, injury and reconstruction.

Each protocol is a function returning the snapshots and the time series that
:func:`ecmfate.io.write_run` stores; the CLI commands of the same names wrap them.

One time step (model-notes sec. 5; the 3D relative's order) is::

    fields (PIC rho, rho_l, rho_R, grad rho) from the current state
    -> cell insemination -> [after injury] fibre diamonds with P_f, signal insemination and death
    -> cell growth -> link update (unlink at nu_d, link crossings at nu_l)
    -> W~_k from the local alignment -> constrained minimisation (relax)
    -> [after injury] SPH transport of the signals

The constraints are checked after every minimisation (``relax`` raises when they are not
met); the step also checks the energy for NaN/inf, and a failure is re-raised as
:class:`SimulationError` naming the simulated time.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from . import rng as rng_mod
from .neighbours import crossing_pairs
from .params import PAPER_AREA, PAPER_N_OMEGA, Params
from .state import Tissue, wrap_positions

__all__ = ["initial_network", "seed_cells", "homeostasis", "injure", "reconstruct", "timeseries_of", "SimulationError",
           "ProtocolRun"]


class SimulationError(RuntimeError):
    """A simulation that cannot go on (constraint or energy failure), with the time at which it happened."""


@dataclass
class ProtocolRun:
    snapshots: list[Tissue] = field(default_factory=list)
    timeseries: dict[str, np.ndarray] = field(default_factory=dict)


# ------------------------------------------------------------------ initial state
def initial_network(params: Params, seed: int) -> Tissue:
    """The paper's homeostasis start: ``n_fibers`` fibre elements with uniform centres and
    angles, each crossing pair linked with probability ``initial_link_fraction`` (0.4) at
    the intersection point; no cells, no signals."""
    gen = rng_mod.stream(seed, "initial", params.stream_key())
    L = params.box_length
    m = params.n_fibers
    Y = gen.uniform(-0.5 * L, 0.5 * L, size=(m, 2))
    theta = gen.uniform(-0.5 * np.pi, 0.5 * np.pi, size=m)
    tissue = Tissue(box_length=L, Y=wrap_positions(Y, L), theta=theta, is_new=np.zeros(m, bool),
                    W_cell=np.full(m, params.W0), t=0.0, phase="initial")
    pairs, s, t = crossing_pairs(tissue.Y, tissue.theta, params.L_f, L)
    take = gen.random(len(pairs)) < params.initial_link_fraction
    tissue.add_links(pairs[take], np.stack([s[take], t[take]], axis=1))
    _refresh_cell_fiber_strength(tissue, params)
    return tissue


def seed_cells(tissue: Tissue, params: Params, seed: int) -> Tissue:
    """``homeostasis_start = "seeded"``: add ``n_cells_target`` cells of radius R_new at uniform
    positions (eta ~ U[0, 1]) to ``tissue`` in place, from their own random stream (so the
    initial network is the same as without them). Returns the tissue."""
    gen = rng_mod.stream(seed, "seeded_cells", params.stream_key())
    L = tissue.box_length
    n = params.n_cells_target
    X = wrap_positions(gen.uniform(-0.5 * L, 0.5 * L, size=(n, 2)), L)
    tissue.add_cells(X, np.full(n, params.R_new), gen.random(n))
    return tissue


def _refresh_cell_fiber_strength(tissue: Tissue, params: Params) -> None:
    from .mechanics import cell_fiber_strength

    tissue.W_cell = cell_fiber_strength(tissue, params)


# --------------------------------------------------------------------- recording
_TS = ("t", "n_cells", "n_fibers", "n_links", "n_signals", "energy", "max_overlap", "max_link_error",
       "relax_iterations", "relax_residual")


def _row(tissue: Tissue, info, params: Params) -> dict:
    from .mechanics import constraint_violations, energy

    if info is None:
        e = energy(tissue, params)
        ov, le = constraint_violations(tissue, params)
        it, res = 0, float("nan")
    else:
        e, ov, le, it = info.energy, info.max_overlap, info.max_link_error, info.iterations
        res = info.residual
    return {"t": tissue.t, "n_cells": tissue.n_cells, "n_fibers": tissue.n_fibers, "n_links": tissue.n_links,
            "n_signals": tissue.n_signals, "energy": e, "max_overlap": ov, "max_link_error": le,
            "relax_iterations": it, "relax_residual": res}


def _diag_row(tissue: Tissue, f, params: Params) -> dict:
    """The band diagnostics of one recorded step (:mod:`ecmfate.diagnostics`), from the step's fields."""
    from .diagnostics import band_row

    return band_row(tissue, f, params)


def _columns(rows: list[dict]) -> dict[str, np.ndarray]:
    from .diagnostics import DIAGNOSTIC_COLUMNS, INT_COLUMNS

    ints = {"n_cells", "n_fibers", "n_links", "n_signals", "relax_iterations", *INT_COLUMNS}
    # the band diagnostics are written when every row has them (homeostasis and reconstruction)
    keys = list(_TS) + [k for k in DIAGNOSTIC_COLUMNS if rows and all(k in r for r in rows)]
    return {k: np.array([r[k] for r in rows], dtype=np.int64 if k in ints else np.float64) for k in keys}


def timeseries_of(snapshots: list[Tissue], params: Params, relax_infos=None) -> dict[str, np.ndarray]:
    """Time series with one row per given state (used by init/relax/injure)."""
    infos = relax_infos or [None] * len(snapshots)
    return _columns([_row(s, i, params) for s, i in zip(snapshots, infos)])


class _Progress:
    """A progress line on stderr every few seconds: simulated time, steps/s, ETA."""

    def __init__(self, label, t0, t1, enabled, every=5.0):
        self.label, self.t0, self.t1, self.enabled, self.every = label, t0, t1, enabled, every
        self.start = self.last = time.monotonic()
        self.steps = 0

    def tick(self, t):
        self.steps += 1
        now = time.monotonic()
        if not self.enabled or now - self.last < self.every:
            return
        self.last = now
        el = now - self.start
        rate = self.steps / el if el > 0 else float("nan")
        frac = (t - self.t0) / max(self.t1 - self.t0, 1e-300)
        eta = el * (1 - frac) / frac if frac > 0 else float("nan")
        print(f"[{self.label}] t = {t:8.3f} / {self.t1:.3f} t_ref  ({100 * frac:5.1f} %)  {rate:7.1f} steps/s  "
              f"elapsed {el:6.1f} s  ETA {eta:6.1f} s", file=sys.stderr, flush=True)

    def done(self, t):
        if self.enabled:
            el = time.monotonic() - self.start
            print(f"[{self.label}] finished t = {t:.3f} t_ref: {self.steps} steps in {el:.1f} s "
                  f"({self.steps / max(el, 1e-9):.1f} steps/s)", file=sys.stderr, flush=True)


def _snapshot_steps(n_steps: int, dt: float, every: float, times) -> set[int]:
    """Step indices (1-based, after the step) at which a snapshot is taken."""
    out = {n_steps}
    if every > 0:
        k = 1
        while k * every <= n_steps * dt + 1e-9:
            out.add(int(round(k * every / dt)))
            k += 1
    for t in times:
        s = int(round(t / dt))
        if 1 <= s <= n_steps:
            out.add(s)
    return {s for s in out if 1 <= s <= n_steps}


# ---------------------------------------------------------------------- stepping
#: A reconstruction stops (SimulationError) when the tissue holds more than this many times the fibre
#: elements it started the homeostasis with (``n_fibers``, Table 1's density). Not in the paper: a
#: numerical safety. nu_f's density stop psi((1 - rho/rho_s)/h_s) keeps every run of the paper's grid
#: below 0.95 of that count (the densest, regular nu_f* 2, P_f 0.5: 1508 of 1603); a count beyond
#: twice it means the stop did not hold, as on a PIC grid much finer than Table 1's boxes (N_omega
#: forced to 1444 on 150 units: every gap between agents reads as an edge, and the fibres ran away to
#: 7x the density, each step slower than the last; docs/performance.md).
FIBER_DENSITY_LIMIT = 2.0


def _check_fiber_density(tissue: Tissue, params: Params) -> None:
    limit = FIBER_DENSITY_LIMIT * params.n_fibers
    if tissue.n_fibers > limit:
        box = params.domain_area / params.N_omega
        raise SimulationError(
            f"{tissue.n_fibers} fibre elements in {params.domain_area:g} units of area, more than "
            f"{FIBER_DENSITY_LIMIT:g} x n_fibers = {limit:g}: nu_f's density stop did not hold (PIC boxes of "
            f"{box:.3g} units each, N_omega = {params.N_omega}; Table 1's are {PAPER_AREA / PAPER_N_OMEGA:.3g}; "
            f"N_omega = 0 derives the paper's box size)")


def _run_phase(tissue: Tissue, params: Params, gen: np.random.Generator, duration: float, phase: str,
               injury_processes: bool, cell_cap: int | None, label: str, progress: bool):
    """Advance ``tissue`` by ``duration``; returns (snapshots taken, time-series rows)."""
    from . import events, fields, mechanics, signals

    dt = params.dt
    n_steps = int(round(duration / dt))
    snap_at = _snapshot_steps(n_steps, dt, params.snapshot_every, params.snapshot_times)
    t_start = tissue.t
    snaps, rows = [], []
    prog = _Progress(label, t_start, t_start + n_steps * dt, progress)
    nl = None
    for step in range(1, n_steps + 1):
        t_now = t_start + step * dt
        try:
            f = fields.compute_fields(tissue, params)
            if cell_cap is None or tissue.n_cells < cell_cap:
                events.inseminate_cells(tissue, f, params, gen)
                if cell_cap is not None and tissue.n_cells > cell_cap:
                    # keep the first births of this step (in sampling order) up to the cap
                    tissue.remove_cells(np.arange(tissue.n_cells) >= cell_cap)
            if injury_processes:
                events.inseminate_fibers(tissue, f, params, gen)
                _check_fiber_density(tissue, params)
                events.inseminate_signals(tissue, f, params, gen)
                events.kill_signals(tissue, params, gen)
            events.grow_cells(tissue, params, gen)
            events.update_links(tissue, params, gen)
            tissue.W_cell = mechanics.cell_fiber_strength(tissue, params)
            tissue, info = mechanics.relax(tissue, params, nl)
            nl = info.neighbour_lists  # Verlet lists (and warm start) carried to the next step
            if not math.isfinite(info.energy):
                raise SimulationError(f"energy is {info.energy} after relaxation")
            if injury_processes and tissue.n_signals:
                Z, _ = signals.transport_signals(tissue.Z, tissue.Y, tissue.theta, params, dt)
                tissue.Z = wrap_positions(Z, tissue.box_length)
        except SimulationError as exc:
            raise SimulationError(f"{label} failed at t = {t_now:.4f} t_ref (step {step}): {exc}") from None
        except (RuntimeError, FloatingPointError, ValueError) as exc:
            raise SimulationError(f"{label} failed at t = {t_now:.4f} t_ref (step {step}): {exc}") from None
        tissue.t = t_now
        tissue.phase = phase
        if step % params.record_every == 0 or step == n_steps or step in snap_at:  # every snapshot has its row
            rows.append({**_row(tissue, info, params), **_diag_row(tissue, f, params)})
        if step in snap_at:
            snaps.append(tissue.copy())
        prog.tick(tissue.t)
    prog.done(tissue.t)
    return tissue, snaps, rows


def homeostasis(params: Params, seed: int, progress: bool = False) -> ProtocolRun:
    """From the initial network to a tissue at equilibrium (model-notes sec. 9.1).

    Cells are inseminated by nu_a(X) with rho_R = 0 (no signals), grow, and fibres link
    and unlink with the tissue's (chi_l, nu_d); no fibre or signal insemination. The cell
    population is capped at ``n_cells_target`` when ``cell_population_cap`` is on
    (documented in docs/model.md). The last snapshot has phase "homeostasis"."""
    initial = initial_network(params, seed)
    if params.homeostasis_start == "seeded":
        seed_cells(initial, params, seed)
    gen = rng_mod.stream(seed, "homeostasis", params.stream_key())
    from .mechanics import relax

    start, info0 = relax(initial, params)
    start.phase = "initial"
    cap = params.n_cells_target if params.cell_population_cap != "never" else None
    tissue, snaps, rows = _run_phase(start.copy(), params, gen, params.t_homeostasis, "homeostasis", False, cap,
                                     "homeostasis", progress)
    if not snaps or snaps[-1].t != tissue.t:
        snaps.append(tissue.copy())
    first = {**_row(start, info0, params), **_diag_row(start, None, params)}
    return ProtocolRun(snapshots=[start] + snaps, timeseries=_columns([first] + rows))


def injure(tissue: Tissue, params: Params) -> list[Tissue]:
    """Remove every cell and fibre whose centre lies in [-x_max/2, x_max/2] x [-y_max, y_max]
    with their links. Returns [pre-injury tissue (phase "homeostasis"), injured tissue]."""
    from . import events

    pre = tissue.with_phase("homeostasis")
    injured = events.injure(pre.copy(), params)
    injured.phase = "injured"
    return [pre, injured]


def reconstruct(pre_injury: Tissue, injured: Tissue, params: Params, seed: int,
                progress: bool = False) -> ProtocolRun:
    """The repair phase: ``t_reconstruction`` t_ref with every process on (fibre diamonds
    at nu_f* with P_f, signals at nu_R* dying at nu_D*, SPH transport, cell insemination
    by nu_a(X) including rho_R, growth, linking); the cell population cap of the
    homeostasis (``cell_population_cap``) stays in force. Snapshot 0 is the pre-injury tissue
    (phase "homeostasis") and snapshot 1 the injured one, so the file is self-contained for
    Upsilon."""
    if pre_injury.phase != "homeostasis":
        raise ValueError(f"the first snapshot must be the pre-injury tissue (phase 'homeostasis'), "
                         f"got phase {pre_injury.phase!r}; run 'ecmfate injure' first")
    if injured.phase != "injured":
        raise ValueError(f"the last snapshot must be the injured tissue (phase 'injured'), got {injured.phase!r}; "
                         "run 'ecmfate injure' first")
    gen = rng_mod.stream(seed, "reconstruction", params.stream_key())
    tissue = injured.copy()
    cap = params.n_cells_target if params.cell_population_cap == "always" else None
    tissue, snaps, rows = _run_phase(tissue, params, gen, params.t_reconstruction, "reconstruction", True, cap,
                                     "reconstruction", progress)
    first = [pre_injury.copy(), injured.copy()]
    return ProtocolRun(snapshots=first + snaps,
                       timeseries=_columns([{**_row(injured, None, params), **_diag_row(injured, None, params)}]
                                           + rows))
