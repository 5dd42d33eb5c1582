"""The trained policy as a controller: the same ``reset(n)`` / ``act(obs)`` as the baselines.

At evaluation it is deterministic: the Gaussian policy's mean (PPO-Lag, A2C-Lag) or TD3-Lag's
deterministic actor without exploration noise, mapped onto the action box (mA), after the
observation normaliser saved with the model. It reads the actor's current weights on every
call (no copy). The env's shield stands behind
it as behind every baseline.

``precision``: the arithmetic of the forward pass. ``"float64"`` (the default) evaluates the
trained float32 weights exactly widened to float64, the precision the exported device runtime
(:mod:`neuromod.device`) computes in, so what an evaluation reports is what the device runs,
to 1e-9 mA rather than to float32 rounding; ``"float32"`` is the actor's own training-time
arithmetic, its ``deterministic`` action bit for bit.

    >>> ctrl = LearnedController.from_checkpoint("runs/quickstart/checkpoint.pt")  # doctest: +SKIP
    >>> ctrl.reset(8)                                                              # doctest: +SKIP
    >>> amplitude_ma = ctrl.act(obs)  # (8, obs_dim) -> (8, n_channels), mA        # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from neuromod.burst import BURST, BurstConfig, BurstSchedule
from neuromod.learn.checkpoint import load_checkpoint
from neuromod.learn.ensemble import tanh_
from neuromod.learn.networks import Actor, Tanh
from neuromod.learn.td3_lag import DeterministicActor
from safety import Shield, StimulationLimits
from safety.feasible import FEASIBLE_BOX, box_command, within_bounds

PRECISIONS = ("float64", "float32")
"""The forward pass's arithmetic: float64 (the default; what :mod:`neuromod.device` runs) or
float32 (the actor's own)."""


class LearnedController:
    """A trained actor behind its observation normaliser: the Gaussian
    :class:`~neuromod.learn.networks.Actor` (PPO-Lag, A2C-Lag) or TD3-Lag's
    :class:`~neuromod.learn.td3_lag.DeterministicActor` (acting without its exploration
    noise)."""

    def __init__(
        self,
        actor: Actor | DeterministicActor,
        obs_mean: np.ndarray | None = None,
        obs_var: np.ndarray | None = None,
        obs_clip: float = 10.0,
        *,
        name: str = "learned",
        precision: str = "float64",
        action_map: dict | None = None,
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be 'float64' or 'float32', got {precision!r}")
        self.name = name
        self.precision = precision
        self.actor = actor
        self.obs_mean = None if obs_mean is None else np.array(obs_mean, dtype=np.float64)
        self.obs_var = None if obs_var is None else np.array(obs_var, dtype=np.float64)
        self.obs_clip = float(obs_clip)
        self.action_map = _checked_action_map(action_map)
        m = self.action_map
        self._map_lower = (
            None if m is None or "lower_ma" not in m else np.array(m["lower_ma"], float)
        )
        self._box_limits = (
            None if m is None or "limits" not in m else StimulationLimits(**m["limits"])
        )
        self._device = next(actor.parameters()).device
        self._on_cpu = self._device.type == "cpu"
        self._std = None if obs_var is None else np.sqrt(self.obs_var + 1e-8)
        # feasible_box / burst: (shield, previous command, burst schedule or None)
        self._box: tuple[Shield, np.ndarray, BurstSchedule | None] | None = None
        if isinstance(actor, DeterministicActor):
            self._layers, self._squash = _layers(actor.net), "tanh"
        else:
            self._layers, self._squash = _layers(actor.mean), actor.squash
        if precision == "float64" and any(s[0] == "module" for s in self._layers):
            raise ValueError(
                "precision='float64' evaluates Linear, Tanh and ReLU layers only; this actor "
                "has others: use precision='float32'"
            )
        # The box map in float32, as the actor's own ``to_box`` computes it.
        self._low = actor.low.detach().cpu().numpy()
        self._high = actor.high.detach().cpu().numpy()
        self._range = (actor.high - actor.low).detach().cpu().numpy()
        # float64: the float32 box widened exactly, its width computed in float64.
        self._low64 = self._low.astype(np.float64)
        self._range64 = self._high.astype(np.float64) - self._low64

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, *, name: str = "learned", precision: str = "float64"
    ) -> LearnedController:
        """Load from a training checkpoint (the file, or the run folder holding it); CPU."""
        state = load_checkpoint(path)
        spec = state["actor_spec"]
        if spec.get("kind") == "deterministic":  # TD3-Lag
            actor = DeterministicActor.from_spec(spec)
        else:
            actor = Actor.from_spec(spec)
        actor.load_state_dict(state["actor"])
        actor.eval()
        rms = state["obs_rms"]
        mean = None if rms is None else rms["mean"].numpy()
        var = None if rms is None else rms["var"].numpy()
        return cls(
            actor,
            mean,
            var,
            state["obs_clip"],
            name=name,
            precision=precision,
            action_map=state.get("action_map"),
        )

    @property
    def n_channels(self) -> int:
        m = self.action_map
        return int(self.actor.low.shape[0]) if m is None else int(m["n_channels"])

    def reset(self, n_envs: int) -> None:
        """A new episode. The policy is a function of the current observation; a policy
        acting into the shield's box (``feasible_box``) also keeps the command it sent, the
        centre of the next period's box, which starts again from the initial command."""
        self._box = None

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """``(n, obs_dim)`` observations as the actor sees them: standardised by the training
        statistics and clipped to +-``obs_clip`` (unchanged without a normaliser)."""
        if self.obs_mean is None:
            return obs
        return np.clip((obs - self.obs_mean) / self._std, -self.obs_clip, self.obs_clip)

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Observation ``(n, obs_dim)`` -> amplitude ``(n, n_channels)``, mA (float64); a
        single ``(obs_dim,)`` observation gives ``(n_channels,)``."""
        raw = np.asarray(observation, dtype=np.float64)
        single = raw.ndim == 1
        raw = raw.reshape(1, -1) if single else raw
        obs = self.normalize(raw)
        if self.precision == "float64":
            u = self._to_ma(self._act64(obs), raw)
            return u[0] if single else u
        x = torch.from_numpy(obs.astype(np.float32))
        if self._on_cpu:
            a = _forward(self._layers, x)
            f = (a.tanh_() if self._squash == "tanh" else a.clamp_(-1.0, 1.0)).numpy()
        else:
            a = _forward(self._layers, x.to(self._device))
            f = (a.tanh_() if self._squash == "tanh" else a.clamp_(-1.0, 1.0)).cpu().numpy()
        # u = low + (f(a) + 1) / 2 (high - low): float32 operations in the actor's order, so
        # the result is the actor's ``deterministic`` bit for bit.
        u = self._to_ma((self._low + (f + 1.0) * 0.5 * self._range).astype(np.float64), raw)
        return u[0] if single else u

    def _to_ma(self, u: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """The action in mA: as it is, or, for a policy trained on fractions of each
        patient's programmed window, ``a_min + a (top - a_min)`` with the top the
        observation carries (:func:`neuromod.envs.neuromod_env.window_command`)."""
        m = self.action_map
        if m is None:
            return u
        if m["kind"] in (FEASIBLE_BOX, BURST):
            return self._box_command(u, raw)
        i, c = m["upper_index"], m["n_channels"]
        lo = self._map_lower
        return lo + u * (raw[:, i : i + c] - lo)

    def _box_command(self, f: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """``feasible_box``: the action mapped into the box the stimulator's shield allows
        after this controller's previous command (:func:`safety.feasible.box_command`), the
        shield rebuilt from the limits and each patient's programmed top as observed (exact:
        programmed tops are float32 numbers)."""
        m = self.action_map
        n = len(raw)
        if self._box is None or self._box[1].shape[0] != n:
            i, c = m["upper_index"], m["n_channels"]
            tops = None if i is None else raw[:, i : i + c].copy()
            shield = Shield(self._box_limits, m["dt_s"], window_upper_ma=tops)
            schedule = None
            if m["kind"] == BURST:
                schedule = BurstSchedule(BurstConfig(**m["burst"]), m["dt_s"], c)
                schedule.reset(n)
                top = np.broadcast_to(np.asarray(self._box_limits.upper_ma, float), (n, c))
                self._burst_top = top if tops is None else np.minimum(top, tops)
            prev0 = np.tile(np.asarray(m["initial_ma"], float), (n, 1))
            self._box = (shield, prev0, schedule)
        shield, prev, schedule = self._box
        lo, hi = shield.bounds(prev)
        total = shield.limits.total_ma
        if schedule is None:
            u = box_command(f, prev, lo, hi, total, m.get("centre", "hold"), shield.window)
        else:
            # A burst decided at a detection, run at the stimulator's ramps.
            detected = raw[:, m["detected_index"]] > 0.5
            lower = np.asarray(self._box_limits.lower_ma, float)
            target, _ = schedule.step(detected, f, self._burst_top, lower)
            u = within_bounds(target, lo, hi, total)
        self._box = (shield, u.copy(), schedule)
        return u

    def _act64(self, obs: np.ndarray) -> np.ndarray:
        """The forward pass in float64 on the weights widened exactly (on the CPU)."""
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float64))
        a = _forward(self._layers, x, torch.float64)
        f = (a.tanh_() if self._squash == "tanh" else a.clamp_(-1.0, 1.0)).numpy()
        return self._low64 + (f + 1.0) * 0.5 * self._range64


def _checked_action_map(m: dict | None) -> dict | None:
    """A checkpoint's ``action_map`` (None: actions in mA), checked."""
    if m is None:
        return None
    if m.get("kind") in (FEASIBLE_BOX, BURST):
        c = int(m["n_channels"])
        i = m.get("upper_index")
        extra = {}
        if m["kind"] == BURST:
            extra = {
                "burst": BurstConfig(**m["burst"]).as_dict(),
                "detected_index": int(m["detected_index"]),
            }
        if m["kind"] == FEASIBLE_BOX:
            extra = {"centre": str(m.get("centre", "hold"))}
        return {
            **extra,
            "kind": m["kind"],
            "n_channels": c,
            "limits": dict(m["limits"]),
            "dt_s": float(m["dt_s"]),
            "initial_ma": [float(x) for x in m["initial_ma"]],
            "upper_index": None if i is None else int(i),
        }
    if m.get("kind") != "window_fraction":
        raise ValueError(
            f"unknown action_map kind {m.get('kind')!r} (allowed: window_fraction, feasible_box, burst)"
        )
    return {
        "kind": "window_fraction",
        "upper_index": int(m["upper_index"]),
        "n_channels": int(m["n_channels"]),
        "lower_ma": [float(x) for x in m["lower_ma"]],
    }


def _layers(mlp: torch.nn.Sequential) -> list[tuple]:
    """The MLP's steps with its parameters as detached views (they follow every in-place
    update of the weights: optimiser steps, ``load_state_dict``)."""
    steps: list[tuple] = []
    for layer in mlp:
        if isinstance(layer, torch.nn.Linear):
            steps.append(("linear", layer.bias.detach(), layer.weight.detach().t()))
        elif isinstance(layer, Tanh):  # the learners' tanh (2 sigmoid(2x) - 1), in place
            steps.append((tanh_,))
        elif isinstance(layer, torch.nn.Tanh | torch.nn.ReLU):
            steps.append((torch.tanh if isinstance(layer, torch.nn.Tanh) else torch.relu,))
        else:
            steps.append(("module", layer))
    return steps


def _forward(steps: list[tuple], x: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """The MLP on ``x``: the same products as calling it under ``torch.no_grad()``, without
    the module and autograd bookkeeping (a third of the time for one observation, which is
    what a device asks for every control period). ``dtype``: the parameters widened to it
    (float64) for this call; None: as they are."""
    for step in steps:
        if step[0] == "linear":
            if dtype is None:
                x = torch.addmm(step[1], x, step[2])
            else:
                x = torch.addmm(step[1].to("cpu", dtype), x, step[2].to("cpu", dtype))
        elif step[0] == "module":
            with torch.no_grad():
                x = step[1](x)
        else:
            x = step[0](x)
    return x
