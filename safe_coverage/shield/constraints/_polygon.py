"""Inscribed regular polygons: the QP's inner approximation of a disc constraint."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import check_int
from .base import clamp_tiny

#: Circumradius factor of the QP polygons: a QP answer at a vertex keeps a margin of
#: ~2e-7 r^2 on the exact disc instead of sitting on it, more than the backends' feasibility
#: tolerance carries it outwards (the torch-native backends overshoot a vertex by up to
#: ~8e-9 r^2), so a full-speed answer is not pulled back by rounding and flagged as a
#: certificate fallback (`tests/test_shield.py::test_full_speed_nominals_are_not_flagged`).
POLYGON_SHRINK = 1.0 - 1e-7


def polygon_normals(sides: int, dtype=torch.float64) -> Tensor:
    """`[M, 2]` outward unit normals of a regular `M`-gon with a vertex at angle 0.

    The polygon inscribed in the disc of radius `r` is `{z : n_m . z <= r cos(pi/M)}`.
    """
    k = torch.arange(sides, dtype=dtype)
    ang = (2 * k + 1) * math.pi / sides
    return torch.stack([torch.cos(ang), torch.sin(ang)], -1)


def rotate_to(normals: Tensor, direction: Tensor) -> Tensor:
    """Rotate `normals [M, 2]` so the polygon's vertex points along `direction [..., 2]`.

    Returns `[..., M, 2]`. A zero direction keeps the vertex at angle 0.
    """
    dx, dy = direction[..., 0], direction[..., 1]
    n2 = dx * dx + dy * dy
    inv = torch.rsqrt(clamp_tiny(n2))
    cx = torch.where(n2 > 0, dx * inv, torch.ones_like(dx))
    cy = dy * inv  # 0 where the direction is 0
    return _rotate(cx.unsqueeze(-1), cy.unsqueeze(-1), normals[:, 0], normals[:, 1])


def _rotate(cx: Tensor, cy: Tensor, nx: Tensor, ny: Tensor) -> Tensor:
    """`(cx + i cy) (nx + i ny)` as `[..., 2]` (broadcast)."""
    if torch.compiler.is_compiling():
        # inductor has no complex code generation (eager kernels would split the graph)
        return torch.stack((cx * nx - cy * ny, cx * ny + cy * nx), -1)
    # eager: the complex product; view_as_real interleaves x, y without a stack
    return torch.view_as_real(torch.complex(cx, cy) * torch.complex(nx, ny))


def check_sides(owner: str, sides: int) -> int:
    return check_int(owner, "sides", sides, minimum=3)


def chord_fan(
    axis: Tensor, dist: Tensor, radius: Tensor, reach: Tensor | float, chords: int
) -> tuple[Tensor, Tensor]:
    """Conservative linear rows for the disc constraint `||z - c|| <= radius` around `z = 0`.

    `z = 0` lies inside the disc at distance `dist` from its centre `c`, and
    `axis` points from `c` towards `z = 0` (any vector along it; its norm is
    ignored). Only points with `||z|| <= reach` matter (the rest of the QP keeps the
    answer there). The rows are the `2 K` chords (`K = chords`) of a polygon
    inscribed in the circle, its vertices at angles `0, +-phi, ..., +-K phi` from the
    axis, with `K phi = theta_E` the angle at which the circle leaves the ball
    `||z|| <= reach` (`pi`: the whole inscribed `2K`-gon). The vertex on the axis
    lies on the circle, the others at `(1 - 1e-9) radius`: every chord end away from
    that vertex keeps a margin against rounding, and `z = 0` (between the centre and
    the vertex on the axis) satisfies every row with slack `>= 0` -- exactly `0` when
    `dist = radius`, without any clamping that would push a chord outward.

    Why it is conservative: each chord joins two points of the closed disc, so inside its
    angular sector (`phi < pi`) its row keeps `||z - c|| <= radius`; beyond
    `theta_E` a point outside the disc is farther than `reach` from `z = 0`
    (`||c + s e(theta)||` grows with `s >= radius >= dist` and with `theta`). The
    angles come from half-angle formulas (square roots only).

    Args:
        axis: `[..., 2]`.
        dist: `[...]` distance of `z = 0` from the centre, `<= radius`.
        radius: `[...]` disc radius.
        reach: `[...]` or a float (`inf`: the whole circle).
        chords: `K >= 1` chords per side. With `K = 1` and an unbounded reach the
            fan is a thin wedge around the axis (`theta_E` is capped just below
            `pi`), inner except far behind the centre.

    Returns:
        `(normals [..., 2K, 2], slack [..., 2K])`: unit rows `normals . z <= slack`,
        the `K` chords on the positive side first (inner to outer), then their mirrors.
    """
    tiny = torch.finfo(dist.dtype).tiny ** 0.5
    d = dist.clamp_min(tiny)
    ax, ay = axis[..., 0], axis[..., 1]
    alen = (ax * ax + ay * ay).sqrt()
    inv = 1.0 / alen.clamp_min(tiny)
    # a zero axis (z = 0 at the centre): any direction
    cx = torch.where(alen > tiny, ax * inv, torch.ones_like(ax))
    cy = ay * inv
    r_in = radius * POLYGON_SHRINK
    # ||circle(theta) - 0||^2 = r^2 + d^2 - 2 r d cos(theta) = reach^2 at theta_E
    cos_e = (r_in * r_in + d * d - reach * reach * (1 + 1e-6)) / (2.0 * r_in.clamp_min(tiny) * d)
    # theta_E < pi: a chord spanning pi (K = 1, unbounded reach) would bound nothing;
    # phi >= 1e-3: a shorter chord would tilt with the vertex shrink (covering more of
    # the arc than needed stays conservative)
    cos_e = torch.nan_to_num(cos_e, nan=-1.0).clamp(-1.0 + 1e-12, math.cos(1e-3 * chords))
    # (cos, sin) of phi = theta_E / K: half-angle formulas for K a power of two
    halvings = int(math.log2(chords))
    if 2**halvings == chords:
        c_prev, c = cos_e, cos_e
        for _ in range(halvings):
            c_prev, c = c, (0.5 * (1.0 + c)).clamp_min(0.0).sqrt()
        s = (0.5 * (1.0 - c_prev)).clamp_min(0.0).sqrt() if halvings else None
        if s is None:  # K = 1: phi = theta_E
            s = (1.0 - cos_e * cos_e).clamp_min(0.0).sqrt()
    else:
        phi = torch.acos(cos_e) * (1.0 / chords)
        c, s = torch.cos(phi), torch.sin(phi)
    # vertices in the axis frame (origin z = 0, x along the axis, centre at (-d, 0)):
    # P_0 = (r - d, 0) on the circle, P_k = r_in (cos k phi, sin k phi) - (d, 0)
    px = [radius - dist]
    py = [torch.zeros_like(dist)]
    ck, sk = c, s
    for _ in range(chords):
        px.append(r_in * ck - dist)
        py.append(r_in * sk)
        ck, sk = ck * c - sk * s, sk * c + ck * s
    ax0, ay0 = torch.stack(px[:-1], -1), torch.stack(py[:-1], -1)  # chord starts [..., K]
    tx, ty = torch.stack(px[1:], -1) - ax0, torch.stack(py[1:], -1) - ay0
    # outward normal of the edge P_k -> P_k+1 (counter-clockwise): (t_y, -t_x) / |t|
    tinv = torch.rsqrt(clamp_tiny(tx * tx + ty * ty))
    nx, ny = ty * tinv, -tx * tinv
    slack_k = nx * ax0 + ny * ay0
    # to the global frame (complex product with the axis), mirrored side: (n_x, -n_y)
    normals = _rotate(
        cx.unsqueeze(-1), cy.unsqueeze(-1), torch.cat([nx, nx], -1), torch.cat([ny, -ny], -1)
    )
    return normals, torch.cat([slack_k, slack_k], -1)
