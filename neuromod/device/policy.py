"""The learned policy in numpy: :class:`~neuromod.controllers.learned.LearnedController`'s
evaluation action without torch, in the controller's precision.

``precision="float64"`` (the controller's default, and the device runtime's): the float32
weights widened exactly, the normaliser, every layer, the squash and the box map
``low + (f + 1) * 0.5 * (high - low)`` in float64. Numpy's and torch's float64 products and
transcendental functions differ in the last float64 places only (about 1e-16 relative), so
the amplitudes agree with the controller's to about 1e-15 mA: far inside the 1e-9 mA the
device runtime promises. The learners' tanh is evaluated as ``np.tanh`` here (the same
function; ``2 sigmoid(2x) - 1`` is only how torch computes it fast).

``precision="float32"``: the arithmetic follows the controller's step by step, in the same dtypes: the normaliser in
float64 (``clip((obs - mean) / sqrt(var + 1e-8), -clip, clip)``), one cast to float32, every
layer ``x @ W + b`` in float32, the hidden activations (the learners' tanh as
``2 sigmoid(2x) - 1``, ReLU, or tanh), the squash (tanh or clip to [-1, 1]), the box map
``low + (f + 1) * 0.5 * range`` in float32 and a last cast to float64. The normaliser and the
box map are the controller's bit for bit; the float32 matrix products and transcendental
functions are numpy's (OpenBLAS, numpy's SIMD exp/tanh), not torch's (MKL, SLEEF), so they
may round differently in the last float32 place: the amplitudes agree to float32 rounding
(about 1e-7 relative, a few 1e-7 mA on a box of a few mA), as torch's own batched and
one-row products agree with each other.

:meth:`NumpyPolicy.act_into` allocates nothing once its buffers exist for a batch size (the
first call with that ``n``): every intermediate goes into a preallocated array.
"""

from __future__ import annotations

from typing import Any

import numpy as np

LINEAR, SIGMOID_TANH, TANH, RELU = "linear", "sigmoid_tanh", "tanh", "relu"
"""The steps of an exported MLP: a linear layer (weight ``(in, out)`` and bias, float32), the
learners' tanh (``2 sigmoid(2x) - 1``), ``tanh`` and ReLU."""
STEPS = (LINEAR, SIGMOID_TANH, TANH, RELU)
SQUASHES = ("tanh", "clip")
PRECISIONS = ("float64", "float32")
STD_EPS = 1e-8
"""The normaliser's variance floor, as :class:`LearnedController` adds it."""


def _squash_to_box(
    squash: str,
    x: np.ndarray,
    out: np.ndarray,
    one: np.ndarray,
    neg_one: np.ndarray,
    half_range: np.ndarray,
    low: np.ndarray,
) -> np.ndarray:
    """float64: ``out = low + (f(x) + 1) * half_range`` with f = tanh or clip to [-1, 1]
    (``x`` squashed in place); ``half_range`` = 0.5 (high - low)."""
    if squash == "tanh":
        np.tanh(x, out=x)
    else:
        np.maximum(x, neg_one, out=x)
        np.minimum(x, one, out=x)
    np.add(x, one, out=out)
    np.multiply(out, half_range, out=out)
    np.add(low, out, out=out)
    return out


class NumpyPolicy:
    """``(n, obs_dim)`` float64 observations -> ``(n, n_channels)`` float64 amplitudes, mA.

    ``steps``: the MLP, in order (:data:`STEPS`); ``weights`` / ``biases``: one ``(in, out)``
    and one ``(out,)`` float32 array per linear step; ``squash``: ``"tanh"`` or ``"clip"``;
    ``low`` / ``range``: the box, float32; ``obs_mean`` / ``obs_var`` (float64) and
    ``obs_clip``: the normaliser (both None for none).
    """

    def __init__(
        self,
        steps: list[str] | tuple[str, ...],
        weights: list[np.ndarray],
        biases: list[np.ndarray],
        squash: str,
        low: np.ndarray,
        range_: np.ndarray,
        obs_mean: np.ndarray | None = None,
        obs_var: np.ndarray | None = None,
        obs_clip: float = 10.0,
        *,
        high: np.ndarray | None = None,
        precision: str = "float64",
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be 'float64' or 'float32', got {precision!r}")
        self.precision = precision
        steps = tuple(str(s) for s in steps)
        unknown = sorted(set(steps) - set(STEPS))
        if unknown:
            raise ValueError(f"unknown MLP steps {unknown} (allowed: {', '.join(STEPS)})")
        if squash not in SQUASHES:
            raise ValueError(f"squash must be 'tanh' or 'clip', got {squash!r}")
        n_linear = steps.count(LINEAR)
        if not (n_linear == len(weights) == len(biases)) or n_linear == 0:
            raise ValueError(
                f"{n_linear} linear steps for {len(weights)} weights and {len(biases)} biases"
            )
        if steps[-1] != LINEAR:
            raise ValueError("the MLP must end with a linear step")
        self.steps = steps
        self.weights = [np.ascontiguousarray(w, dtype=np.float32) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float32).reshape(-1) for b in biases]
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise ValueError(f"layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[0] != self.weights[i - 1].shape[1]:
                raise ValueError(
                    f"layer {i}: {w.shape[0]} inputs after {self.weights[i - 1].shape[1]} outputs"
                )
        self.squash = squash
        self.low = np.ascontiguousarray(low, dtype=np.float32).reshape(-1)
        self.range = np.ascontiguousarray(range_, dtype=np.float32).reshape(-1)
        self.high = (
            self.low + self.range
            if high is None
            else np.ascontiguousarray(high, dtype=np.float32).reshape(-1)
        )
        # float64: the weights and the box widened exactly, the box's width taken in float64.
        self._w64 = [w.astype(np.float64) for w in self.weights]
        self._b64 = [b.astype(np.float64) for b in self.biases]
        self._low64 = self.low.astype(np.float64)
        self._range64 = self.high.astype(np.float64) - self._low64
        if self.low.shape != self.range.shape or self.low.shape[0] != self.weights[-1].shape[1]:
            raise ValueError(
                f"box of {self.low.shape} / {self.range.shape} for {self.weights[-1].shape[1]} outputs"
            )
        if (obs_mean is None) != (obs_var is None):
            raise ValueError("the normaliser needs both its mean and its variance (or neither)")
        self.obs_mean = None if obs_mean is None else np.array(obs_mean, dtype=np.float64)
        self.obs_var = None if obs_var is None else np.array(obs_var, dtype=np.float64)
        self.obs_clip = float(obs_clip)
        self._std = None if self.obs_var is None else np.sqrt(self.obs_var + STD_EPS)
        if self.obs_mean is not None and self.obs_mean.shape != (self.obs_dim,):
            raise ValueError(
                f"normaliser of shape {self.obs_mean.shape} for obs_dim {self.obs_dim}"
            )
        # Constants as 0-d arrays of the dtype they meet, so no ufunc call converts a Python
        # scalar (an allocation) in the hot path.
        f32, f64 = np.float32, np.float64
        self._c = {
            "one": np.array(1.0, f32),
            "two": np.array(2.0, f32),
            "half": np.array(0.5, f32),
            "zero": np.array(0.0, f32),
            "neg_one": np.array(-1.0, f32),
            "lo": np.array(-self.obs_clip, f64),
            "hi": np.array(self.obs_clip, f64),
            "one64": np.array(1.0, f64),
            "zero64": np.array(0.0, f64),
            "neg_one64": np.array(-1.0, f64),
        }
        self._n = -1
        self._bufs: dict[str, Any] = {}
        self._row: dict[str, Any] | None = None

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.low.shape[0])

    def reset(self, n_envs: int) -> None:
        """Nothing to reset (a function of the current observation); prepares the buffers
        for ``n_envs`` rows, so the first period allocates nothing either."""
        self._buffers(int(n_envs))

    def _buffers(self, n: int) -> dict[str, Any]:
        if n != self._n:
            # The per-row vectors repeated over the n rows: same-shape contiguous operands take
            # numpy's plain loops (a broadcast operand sets up an iterator, which allocates).
            def rows(v: np.ndarray | None) -> np.ndarray | None:
                return None if v is None else np.ascontiguousarray(np.broadcast_to(v, (n, v.size)))

            self._bufs = {
                "h64": [np.empty((n, w.shape[1]), np.float64) for w in self.weights],
                "bias64": [rows(b) for b in self._b64],
                "low64": rows(self._low64),
                "half_range64": rows(0.5 * self._range64),
                "norm": np.empty((n, self.obs_dim), np.float64),
                "x": np.empty((n, self.obs_dim), np.float32),
                "h": [np.empty((n, w.shape[1]), np.float32) for w in self.weights],
                "u": np.empty((n, self.n_channels), np.float32),
                "mean": rows(self.obs_mean),
                "std": rows(self._std),
                "bias": [rows(b) for b in self.biases],
                "low": rows(self.low),
                "range": rows(self.range),
            }
            self._n = n
        return self._bufs

    def act_into(self, obs: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Amplitudes for ``obs`` ``(n, obs_dim)`` (float64) written into ``out``
        ``(n, n_channels)`` (float64) and returned; allocation-free after the first call for
        this ``n`` (or :meth:`reset` with it)."""
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"observation of shape {obs.shape}, expected (n, {self.obs_dim})")
        n = obs.shape[0]
        if out.shape != (n, self.n_channels):
            raise ValueError(f"out of shape {out.shape}, expected ({n}, {self.n_channels})")
        b = self._buffers(n)
        with np.errstate(over="ignore", invalid="ignore"):  # exp(+big) = inf, NaN in: as torch
            if self.precision == "float64":
                return self._forward64(obs, out, b)
            return self._forward(obs, out, b)

    def _forward64(self, obs: np.ndarray, out: np.ndarray, b: dict[str, Any]) -> np.ndarray:
        c = self._c
        x = obs
        if self.obs_mean is not None:
            x = b["norm"]
            np.subtract(obs, b["mean"], out=x)
            np.divide(x, b["std"], out=x)
            np.maximum(x, c["lo"], out=x)
            np.minimum(x, c["hi"], out=x)
        layer = 0
        for step in self.steps:
            if step == LINEAR:
                h = b["h64"][layer]
                np.matmul(x, self._w64[layer], out=h)
                np.add(h, b["bias64"][layer], out=h)
                x = h
                layer += 1
            elif step == RELU:
                np.maximum(x, c["zero64"], out=x)
            else:  # SIGMOID_TANH and TANH: the same function
                np.tanh(x, out=x)
        # low + (f + 1) * 0.5 * (high - low), as the controller ((f + 1) * (0.5 (high - low))
        # is the same float: halving is exact).
        return _squash_to_box(
            self.squash, x, out, c["one64"], c["neg_one64"], b["half_range64"], b["low64"]
        )

    def _forward(self, obs: np.ndarray, out: np.ndarray, b: dict[str, Any]) -> np.ndarray:
        c = self._c
        x = b["x"]
        if self.obs_mean is None:
            np.copyto(x, obs, casting="same_kind")
        else:
            z = b["norm"]
            np.subtract(obs, b["mean"], out=z)
            np.divide(z, b["std"], out=z)
            np.maximum(z, c["lo"], out=z)  # np.clip's order (max, then min), as ufuncs
            np.minimum(z, c["hi"], out=z)
            np.copyto(x, z, casting="same_kind")  # float64 -> float32, as .astype(float32)
        layer = 0
        for step in self.steps:
            if step == LINEAR:
                h = b["h"][layer]
                np.matmul(x, self.weights[layer], out=h)
                np.add(h, b["bias"][layer], out=h)
                x = h
                layer += 1
            elif step == SIGMOID_TANH:  # 2 sigmoid(2x) - 1, as the learners' tanh_
                np.multiply(x, c["two"], out=x)
                np.negative(x, out=x)
                np.exp(x, out=x)
                np.add(x, c["one"], out=x)
                np.divide(c["one"], x, out=x)
                np.multiply(x, c["two"], out=x)
                np.subtract(x, c["one"], out=x)
            elif step == TANH:
                np.tanh(x, out=x)
            else:  # RELU
                np.maximum(x, c["zero"], out=x)
        if self.squash == "tanh":
            np.tanh(x, out=x)
        else:
            np.maximum(x, c["neg_one"], out=x)
            np.minimum(x, c["one"], out=x)
        u = b["u"]
        # low + (f + 1) * 0.5 * range, left to right in float32, then to float64.
        np.add(x, c["one"], out=u)
        np.multiply(u, c["half"], out=u)
        np.multiply(u, b["range"], out=u)
        np.add(b["low"], u, out=u)
        np.copyto(out, u)
        return out

    def act_row(self, obs: np.ndarray, out: np.ndarray) -> np.ndarray:
        """One observation ``(obs_dim,)`` (float64) -> ``out`` ``(n_channels,)`` (float64),
        float64 precision only: the device runtime's call, about half the numpy calls of
        :meth:`act_into`. Each layer is one vector-matrix product with the bias folded in as
        a last weight row against a constant 1 input (``[x, 1] @ [[W], [b]]``), so BLAS adds
        the bias inside the dot product instead of after it: the same function, rounded
        differently in the last float64 place (about 1e-16 relative); the normaliser, the
        activations, the squash and the box map ``low + (f + 1) * (0.5 range)`` (equal to
        ``(f + 1) * 0.5 * range`` bit for bit: halving is exact) as :meth:`act_into`.
        Allocation-free after the first call; the inputs are never NaN in the runtime (its
        observations are bounded), where no floating-point warning can arise."""
        if self.precision != "float64":
            raise ValueError("act_row is the float64 path; this policy is float32")
        r = self._row
        if r is None:
            r = self._row = self._row_buffers()
        x = r["x"]
        xv = x[:-1]
        if self.obs_mean is None:
            np.copyto(xv, obs)
        else:
            np.subtract(obs, r["mean"], out=xv)
            np.divide(xv, r["std"], out=xv)
            np.maximum(xv, r["lo"], out=xv)
            np.minimum(xv, r["hi"], out=xv)
        for w, h, hv, acts in r["layers"]:
            np.dot(x, w, out=hv)
            for a in acts:
                if a == RELU:
                    np.maximum(hv, r["zero"], out=hv)
                else:
                    np.tanh(hv, out=hv)
            x = h
        # x: the last layer's output (no trailing 1).
        return _squash_to_box(
            self.squash, x, out, r["one"], r["neg_one"], r["half_range"], r["low"]
        )

    def _row_buffers(self) -> dict[str, Any]:
        layers, acts = [], None
        n_lin = self.steps.count(LINEAR)
        i = 0
        for step in self.steps:
            if step == LINEAR:
                w = np.concatenate([self._w64[i], self._b64[i][None, :]], axis=0)
                last = i == n_lin - 1
                h = np.ones(w.shape[1] + (0 if last else 1))  # hidden: a trailing constant 1
                acts = []
                layers.append((np.ascontiguousarray(w), h, h if last else h[:-1], acts))
                i += 1
            else:
                acts.append(step)
        x = np.ones(self.obs_dim + 1)
        f64 = np.float64
        return {
            "x": x,
            "layers": layers,
            "mean": self.obs_mean,
            "std": self._std,
            "lo": np.array(-self.obs_clip, f64),
            "hi": np.array(self.obs_clip, f64),
            "zero": np.array(0.0, f64),
            "one": np.array(1.0, f64),
            "neg_one": np.array(-1.0, f64),
            "half_range": 0.5 * self._range64,
            "low": self._low64.copy(),
        }

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Observation ``(n, obs_dim)`` -> amplitude ``(n, n_channels)``, mA (float64, a new
        array); a single ``(obs_dim,)`` observation gives ``(n_channels,)``."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs = obs.reshape(1, -1) if single else obs
        out = self.act_into(obs, np.empty((obs.shape[0], self.n_channels), np.float64))
        return out[0] if single else out
