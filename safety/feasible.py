"""Commands feasible by construction: an action in [-1, 1]^C mapped into the set the shield
allows this period, so the shield has nothing to rewrite.

Given the bounds in force after the previous command ``u0`` (:meth:`safety.Shield.bounds`:
the ramp box clipped into the amplitude window, each patient's programmed top and the charge
bounds, with the floors lowered under the total-current cap), the action ``f`` moves each
channel from its hold point ``h = clip(u0, lo, hi)`` toward one edge of its box:

    v_c = h_c + f_c (hi_c - h_c)   if f_c >= 0,     v_c = h_c + f_c (h_c - lo_c)   if f_c < 0,

so ``f = 0`` holds the command (also where the box is lopsided, as at 0 mA, where the ramp
allows only a rise), ``f = +1`` asks for the box's top and ``-1`` for its floor (with
``centre="middle"``, ``h`` is the box's middle instead and the map is linear), and a
zero-width box (a pinned channel, a window whose floor is its top) gives its one value for
every ``f``. Where the channels together would break the total-current cap, each channel's
excess over its floor shrinks by one common factor

    u = lo + theta (v - lo),    theta = (I_total - sum lo) / (sum v - sum lo),

which keeps the channels' ratio of movement and meets the cap (``sum lo <= I_total`` always
holds for the shield's bounds). The map is continuous and monotone in each ``f_c``; every
output satisfies ``lo <= u <= hi`` and ``sum u <= I_total`` exactly in floating point
(checked, and nudged one rounding step inward where rounding says otherwise), so the shield's
projection returns it unchanged. A non-finite action holds.
"""

from __future__ import annotations

import numpy as np

FEASIBLE_BOX = "feasible_box"
"""The ``action_map`` kind of an action mapped into the shield's box (:func:`box_command`)."""


CENTRES = ("hold", "middle", "target")
"""How an action becomes a command. ``hold``: 0 holds the previous command, +-1 the box's
edges; ``middle``: linear from [-1, 1] onto the box (at an edge of the window, where the box
is lopsided, 0 moves the command inward); ``target``: the action is a target in the whole
amplitude window (linear from [-1, 1] onto [bottom, top], the patient's programmed top
included) and the command is the point of this period's box nearest it, so the command
moves toward the target as fast as the ramps allow, as the clinical controllers do."""


def box_command(
    action: np.ndarray,
    previous_ma: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    total_ma: float,
    centre: str = "hold",
    window: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """``(n, C)`` commands, mA, from actions ``(n, C)`` in [-1, 1] (clipped there; NaN: 0),
    the previous commands and the bounds ``(lower, upper)`` the shield computes from them
    (see the module docstring). ``lower <= upper`` and ``sum(lower) <= total_ma`` per row,
    as :meth:`safety.Shield.bounds` returns them."""
    f = np.atleast_2d(np.asarray(action, dtype=np.float64))
    lo = np.atleast_2d(np.asarray(lower, dtype=np.float64))
    hi = np.atleast_2d(np.asarray(upper, dtype=np.float64))
    prev = np.atleast_2d(np.asarray(previous_ma, dtype=np.float64))
    f = np.clip(np.where(np.isfinite(f), f, 0.0), -1.0, 1.0)
    if centre == "target":
        if window is None:
            raise ValueError('centre="target" needs the window (Shield.window)')
        wlo = np.asarray(window[0], dtype=np.float64)
        whi = np.asarray(window[1], dtype=np.float64)
        return within_bounds(wlo + (f + 1.0) * 0.5 * (whi - wlo), lo, hi, total_ma)
    if centre == "middle":
        h = 0.5 * lo + 0.5 * hi
    elif centre == "hold":
        h = np.minimum(np.maximum(np.where(np.isfinite(prev), prev, lo), lo), hi)
    else:
        raise ValueError(f"centre: {centre!r} (allowed: {', '.join(CENTRES)})")
    v = np.where(f >= 0.0, h + f * (hi - h), h + f * (h - lo))
    return within_bounds(v, lo, hi, total_ma)


def within_bounds(
    target: np.ndarray, lower: np.ndarray, upper: np.ndarray, total_ma: float
) -> np.ndarray:
    """``(n, C)``: each row of ``target`` clipped into ``[lower, upper]`` and, where the
    channels together break the total-current cap, their excess over the floors shrunk by
    one common factor (see the module docstring); exact in floating point, so the shield
    passes it unchanged. A non-finite target entry reads as the floor."""
    lo = np.atleast_2d(np.asarray(lower, dtype=np.float64))
    hi = np.atleast_2d(np.asarray(upper, dtype=np.float64))
    v = np.atleast_2d(np.asarray(target, dtype=np.float64))
    v = np.where(np.isfinite(v), v, lo)
    u = np.minimum(np.maximum(v, lo), hi)
    total = float(total_ma)
    if not np.isfinite(total):
        return u
    s = u.sum(axis=1)
    over = s > total
    if over.any():
        base = lo[over].sum(axis=1)
        theta = np.clip((total - base) / (s[over] - base), 0.0, 1.0)
        w = u[over]
        for _ in range(8):  # rounding: step theta down until the cap holds exactly
            w = np.minimum(
                np.maximum(lo[over] + theta[:, None] * (u[over] - lo[over]), lo[over]), hi[over]
            )
            bad = w.sum(axis=1) > total
            if not bad.any():
                break
            theta = np.where(bad, np.nextafter(theta * (1.0 - 1e-15), 0.0), theta)
        else:
            bad = w.sum(axis=1) > total
            w[bad] = lo[over][bad]  # the floors meet the cap by construction
        u[over] = w
    return u
