"""The two-state Kalman filter step in Python floats: one function that the training stack's
:class:`~neuromod.estimation.BatchKalman` (its per-entry path) and the device runtime
(:mod:`neuromod.device.runtime`) both run, so the estimate a device computes is the
simulation's, operation for operation. Standard library only.

Per measurement ``z`` (predict, then update where ``z`` is finite and inside the gate):

    x = F x + b                 P = (F P) F' + Q
    S = H P H' + r              nu = z - H x             d2 = nu^2 / S
    K = P H' / S                x = x + K nu             P = (I - K H) P (I - K H)' + K r K'

with the innovation gate of :mod:`neuromod.estimation`: ``d2 > gate`` rejects the measurement
(predict only) unless ``max_rejections`` were rejected in a row, in which case P is inflated
by ``d2 / gate`` so the measurement sits on the gate, and it is used.
"""

from __future__ import annotations

import math

STATE_SIZE = 7
"""``state``: x0, x1, p00, p01, p10, p11, and the count of rejections in a row."""
CONST_SIZE = 11
"""``const``: f00, f01, f10, f11, q00, q01, q10, q11, h0, h1, r."""


def filter2(
    state: list,
    const: list,
    zs: list,
    b: list | None,
    gate: float | None,
    max_rejections: int,
    used: list | None = None,
    log_likelihood: float | None = None,
) -> tuple[int, int, float | None]:
    """Run the measurements ``zs`` through the filter in ``state`` (updated in place).

    ``b``: the input term [b0, b1] added at every predict (None: no input); ``gate``: the
    chi-square threshold on d2 (None: no gate); ``used``: a list to append each measurement's
    use to (None: not recorded); ``log_likelihood``: the running sum to add each used
    measurement's Gaussian log-likelihood to (None: not tracked). Returns ``(rejected,
    missing, log_likelihood)``.
    """
    f00, f01, f10, f11, q00, q01, q10, q11, h0, h1, r = const
    x0, x1, p00, p01, p10, p11, streak = state
    n_rej = n_miss = 0
    ll = log_likelihood
    two_pi = 2 * math.pi
    for zt in zs:
        # Predict: x = F x + b; P = (F P) F' + Q.
        x0, x1 = f00 * x0 + f01 * x1, f10 * x0 + f11 * x1
        if b is not None:
            x0, x1 = x0 + b[0], x1 + b[1]
        a00, a01 = f00 * p00 + f01 * p10, f00 * p01 + f01 * p11
        a10, a11 = f10 * p00 + f11 * p10, f10 * p01 + f11 * p11
        p00, p01 = a00 * f00 + a01 * f01 + q00, a00 * f10 + a01 * f11 + q01
        p10, p11 = a10 * f00 + a11 * f01 + q10, a10 * f10 + a11 * f11 + q11
        # Update, where the measurement is finite and inside the gate.
        if not math.isfinite(zt):
            n_miss += 1
            if used is not None:
                used.append(False)
            continue
        ph0, ph1 = p00 * h0 + p01 * h1, p10 * h0 + p11 * h1
        s = h0 * ph0 + h1 * ph1 + r
        nu = zt - (h0 * x0 + h1 * x1)
        d2 = nu * nu / s
        if gate is not None:
            if not d2 <= gate:
                if streak < max_rejections:
                    n_rej += 1
                    streak += 1
                    if used is not None:
                        used.append(False)
                    continue
                # Forced re-acquisition: inflate P so the measurement sits on the gate.
                sc = d2 / gate
                p00, p01, p10, p11 = p00 * sc, p01 * sc, p10 * sc, p11 * sc
                ph0, ph1 = p00 * h0 + p01 * h1, p10 * h0 + p11 * h1
                s = h0 * ph0 + h1 * ph1 + r
                d2 = nu * nu / s
            streak = 0
        k0, k1 = ph0 / s, ph1 / s
        x0, x1 = x0 + k0 * nu, x1 + k1 * nu
        # Joseph form: P = (I - K H) P (I - K H)' + K R K'.
        i00, i01, i10, i11 = 1.0 - k0 * h0, -(k0 * h1), -(k1 * h0), 1.0 - k1 * h1
        m00, m01 = i00 * p00 + i01 * p10, i00 * p01 + i01 * p11
        m10, m11 = i10 * p00 + i11 * p10, i10 * p01 + i11 * p11
        p00, p01 = (
            m00 * i00 + m01 * i01 + r * (k0 * k0),
            m00 * i10 + m01 * i11 + r * (k0 * k1),
        )
        p10, p11 = (
            m10 * i00 + m11 * i01 + r * (k1 * k0),
            m10 * i10 + m11 * i11 + r * (k1 * k1),
        )
        if used is not None:
            used.append(True)
        if ll is not None:
            ll += -0.5 * (math.log(two_pi * s) + d2)
    state[0], state[1], state[2], state[3], state[4], state[5], state[6] = (
        x0,
        x1,
        p00,
        p01,
        p10,
        p11,
        streak,
    )
    return n_rej, n_miss, ll


def is_oscillator(const: list) -> bool:
    """Whether ``const`` has the rhythm oscillator's structure that :func:`filter2_oscillator`
    assumes: H = [1, 0] and a diagonal Q."""
    return const[8] == 1.0 and const[9] == 0.0 and const[5] == 0.0 and const[6] == 0.0


def filter2_oscillator(
    state: list, const: list, zs: list, gate: float | None, max_rejections: int
) -> tuple[int, int]:
    """:func:`filter2` without an input, for H = [1, 0] and diagonal Q (the rhythm
    oscillator, :func:`is_oscillator`): the products with H's 0 and 1 and the sums with Q's
    zero off-diagonal left out. Multiplying by 1 and adding an exact 0 change no finite
    non-zero float, and the covariance's diagonal is positive, so while the state is finite
    it is :func:`filter2`'s bit for bit (``tests/test_device_runtime.py`` holds the two
    equal over gated, forced and missing samples) in two thirds of the operations. Where a
    state turns non-finite (inf * 0 is NaN in :func:`filter2`, not here) the caller redoes
    the block with :func:`filter2`. Returns ``(rejected, missing)``."""
    f00, f01, f10, f11, q00, _q01, _q10, q11, _h0, _h1, r = const
    x0, x1, p00, p01, p10, p11, streak = state
    n_rej = n_miss = 0
    for zt in zs:
        x0, x1 = f00 * x0 + f01 * x1, f10 * x0 + f11 * x1
        a00, a01 = f00 * p00 + f01 * p10, f00 * p01 + f01 * p11
        a10, a11 = f10 * p00 + f11 * p10, f10 * p01 + f11 * p11
        p00, p01 = a00 * f00 + a01 * f01 + q00, a00 * f10 + a01 * f11
        p10, p11 = a10 * f00 + a11 * f01, a10 * f10 + a11 * f11 + q11
        if not math.isfinite(zt):
            n_miss += 1
            continue
        s = p00 + r
        nu = zt - x0
        d2 = nu * nu / s
        if gate is not None:
            if not d2 <= gate:
                if streak < max_rejections:
                    n_rej += 1
                    streak += 1
                    continue
                sc = d2 / gate
                p00, p01, p10, p11 = p00 * sc, p01 * sc, p10 * sc, p11 * sc
                s = p00 + r
                d2 = nu * nu / s
            streak = 0
        k0, k1 = p00 / s, p10 / s
        x0, x1 = x0 + k0 * nu, x1 + k1 * nu
        i00, i10 = 1.0 - k0, -k1
        m00, m01 = i00 * p00, i00 * p01
        m10, m11 = i10 * p00 + p10, i10 * p01 + p11
        p00, p01 = m00 * i00 + r * (k0 * k0), m00 * i10 + m01 + r * (k0 * k1)
        p10, p11 = m10 * i00 + r * (k1 * k0), m10 * i10 + m11 + r * (k1 * k1)
    state[0], state[1], state[2], state[3], state[4], state[5], state[6] = (
        x0,
        x1,
        p00,
        p01,
        p10,
        p11,
        streak,
    )
    return n_rej, n_miss
