"""The minimal image of one coordinate difference in the periodic box, shared by the kernels.

    image(d) = d - L round(d / L),  round(x) = floor(x + 1/2)

Where |d| < L/4 the rounding is exactly 0 (d / L + 1/2 lies in (1/4, 3/4), whose floor is 0) and
d - L * 0 = d, so the kernels skip the division and the floor there: the result is the same bit for
bit (every difference vector of a neighbour-list pair is far shorter than L/4), the cost of a
kernel over a few thousand pairs about 10-20 % lower (2026-12-17; the same numbers, hence no new model
version)."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def image(d, L):
    """d - L floor(d / L + 1/2), with the rounding skipped for |d| < L/4 (identical there)."""
    if -0.25 * L < d < 0.25 * L:
        return d
    return d - L * math.floor(d / L + 0.5)


@njit(cache=True)
def image_scaled(d, L, invL):
    """d - L floor(d invL + 1/2) with invL = 1 / L (the energy kernel's form), the rounding skipped
    for |d| < L/4 (identical there)."""
    if -0.25 * L < d < 0.25 * L:
        return d
    return d - L * math.floor(d * invL + 0.5)
