"""The device runtime: one patient's controller, one control period at a time, with numpy and
the standard library only.

A :class:`DeviceController` holds what :func:`neuromod.device.export_controller` wrote for
one patient and runs the loop a stimulator runs, in the training stack's order:

1. **Estimate** from the period's measured biomarker ``z`` and sensed LFP: the level filter
   (ARX(2, q) in companion form, input ``B [1, u_t, ..., u_{t-q+1}]`` with ``u`` the total
   amplitude applied during the period) and the rhythm filter (the damped oscillator, one
   step per LFP sample), both the training stack's own step
   (:func:`neuromod.device.kalman.filter2`; for the rhythm its bit-identical specialisation
   :func:`~neuromod.device.kalman.filter2_oscillator`) with their innovation gates
   (:mod:`neuromod.estimation`).
2. **Detect** (where the run had a seizure detector): the band-pass run on, sample and hold
   through dropouts, blanked (the period's LFP read as missing) in a period with stimulation
   on; line length, area and band power over the last window against the calibrated
   thresholds, and the consecutive-window rule (:mod:`neuromod.detection`).
3. **Observe**: level and its standard deviation relative to the untreated level, the rhythm
   amplitude relative to untreated, cos and sin of its phase, the applied amplitude per
   channel over the window top, whether the biomarker passed the gate, then the detector's
   flag, valid and features over thresholds; NaN to 0, clipped to +-100, rounded to float32
   (:meth:`neuromod.loop.PatientLoop.observation`).
4. **Act**: the exported policy in float64 (:class:`~neuromod.device.policy.NumpyPolicy`).
5. **Shield**: :meth:`safety.Shield.project_values` from the previous command, the safety
   core's own one-env code: the amplitude window, the charge bounds, the ramps, the
   total-current cap, per-channel fault handling (a channel whose previous command is not
   finite is pinned to its safe default) and the verified fallback (hold).

The command comes out in mA and is what the next period's estimate takes as applied.

Each operation is the training stack's, in its order, in float64, so the estimate and the
observation are the simulation's bit for bit and the command agrees with the training
stack's (:class:`~neuromod.controllers.learned.LearnedController` behind the env's shield)
to the rounding of the policy's matrix products (measured: about 1e-15 mA; promised: 1e-9
mA, ``tests/test_device_runtime.py``).

Memory: every array is allocated at construction; a period allocates only short-lived Python
floats and lists that it frees before it returns (``tracemalloc``: under 256 B retained,
tracemalloc's own bookkeeping, and a transient peak of about 2 kB that does not grow with the
number of periods). See
``docs/device.md`` for the artifact and how to port this loop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from neuromod.burst import BURST, BurstConfig, BurstSchedule
from neuromod.device.kalman import filter2, filter2_oscillator, is_oscillator
from neuromod.device.policy import NumpyPolicy
from neuromod.memory import (
    MEMORY_DETECT_TAU_S,
    MEMORY_DOSE_TAU_S,
    MEMORY_SINCE_CAP_PERIODS,
    MEMORY_SINCE_CAP_S,
    memory_rate,
)
from safety.feasible import CENTRES, FEASIBLE_BOX, box_command, within_bounds
from safety.limits import StimulationLimits
from safety.shield import Shield

WINDOW_FRACTION = "window_fraction"
"""The action map of a policy acting on fractions of the programmed window."""

OBS_BOUND = 100.0
"""Observations are clipped to +-OBS_BOUND (:data:`neuromod.loop.OBS_BOUND`)."""
SUM_IN_ORDER_MAX = 8
"""Fewer channels than this are summed in Python in order, as numpy does for fewer than 8."""


def _bounded(v: float) -> float:
    if v != v:
        return 0.0
    return min(max(v, -OBS_BOUND), OBS_BOUND)


class _Detector:
    """The seizure detector of :class:`neuromod.detection.SeizureDetector`, one patient, in
    Python floats and preallocated numpy windows."""

    def __init__(self, p: dict[str, Any]) -> None:
        self.sos = [list(map(float, row)) for row in np.asarray(p["det_sos"], float)]
        self.zi_unit = [list(map(float, row)) for row in np.asarray(p["det_zi_unit"], float)]
        self.features = tuple(str(f) for f in p["det_features"])
        self.thresholds = [float(v) for v in p["det_thresholds"]]
        self.obs_thresholds = [float(v) for v in p["det_obs_thresholds"]]
        self.fs = float(p["det_rate_hz"])
        self.m = int(p["det_window_samples"])
        self.hop = int(p["det_hop_periods"])
        self.consecutive = int(p["det_consecutive"])
        self.all = str(p["det_rule"]) == "all"
        m = self.m
        self._raw = [np.empty(m), np.empty(m)]
        self._filt = [np.empty(m), np.empty(m)]
        self._d = np.empty(max(m - 1, 1))
        self._a = np.empty(m)
        self.values = [0.0] * (2 + len(self.features))  # detected, valid, features / thresholds
        self.reset()

    def reset(self) -> None:
        self._cur = 0
        self._raw[0].fill(np.nan)
        self._filt[0].fill(0.0)
        self._zi = [[0.0, 0.0] for _ in self.sos]
        self._last = math.nan
        self._count = 0
        self.detected = False
        self._periods = 0

    def _bandpass(self, x: list) -> list:
        """The period's samples held through NaN, band-passed: ``(held, y)`` lists."""
        last = self._last
        fresh = last != last
        held = []
        h = last
        any_valid = False
        for v in x:
            if v == v:
                h = v
                any_valid = True
            held.append(h)
        if fresh:
            ahead = 0.0
            for v in x:
                if v == v:
                    ahead = v
                    break
            for i, v in enumerate(held):
                if v != v:
                    held[i] = ahead
            h0 = held[0]
            self._zi = [[zu[0] * h0, zu[1] * h0] for zu in self.zi_unit]
        if any_valid:
            self._last = held[-1]
        zi, sos = self._zi, self.sos
        y = []
        for v in held:
            for s, (b0, b1, b2, _a0, a1, a2) in enumerate(sos):
                z = zi[s]
                out = b0 * v + z[0]
                z[0] = b1 * v - a1 * out + z[1]
                z[1] = b2 * v - a2 * out
                v = out
            y.append(v)
        return y

    def step(self, x: list) -> list:
        """One period of LFP samples (NaN: missing or blanked); the observation entries."""
        y = self._bandpass(x)
        m, k = self.m, len(x)
        src_r, src_f = self._raw[self._cur], self._filt[self._cur]
        self._cur ^= 1
        raw, filt = self._raw[self._cur], self._filt[self._cur]
        if k >= m:
            raw[:] = x[k - m :]
            filt[:] = y[k - m :]
        else:
            raw[: m - k] = src_r[k:]
            raw[m - k :] = x
            filt[: m - k] = src_f[k:]
            filt[m - k :] = y
        self._periods += 1
        vals = self.values
        nf = len(self.features)
        if self._periods % self.hop != 0:
            vals[0] = 1.0 if self.detected else 0.0
            vals[1] = 0.0
            for j in range(nf):
                vals[2 + j] = math.nan
            return vals
        a = self._a
        np.abs(raw, out=a)
        area_sum = float(np.add.reduce(a))
        bad = area_sum != area_sum  # a NaN sample (|x| turns every inf positive)
        hits = 0
        valid = False
        for j, name in enumerate(self.features):
            if bad:
                f = math.nan
            elif name == "line_length":
                d = self._d
                np.subtract(raw[1:], raw[:-1], out=d)
                np.abs(d, out=d)
                f = float(np.add.reduce(d)) * self.fs / (m - 1)
            elif name == "area":
                f = area_sum / m
            else:
                np.multiply(filt, filt, out=a)
                f = float(np.add.reduce(a)) / m
            if j == 0:
                valid = f == f  # the detector's rule: the first feature is a number
            hits += f > self.thresholds[j]
            vals[2 + j] = f / self.obs_thresholds[j]
        positive = valid and (hits == nf if self.all else hits > 0)
        self._count = self._count + 1 if positive else 0
        self.detected = self._count >= self.consecutive
        vals[0] = 1.0 if self.detected else 0.0
        vals[1] = 1.0 if valid else 0.0
        return vals


class DeviceController:
    """One patient's exported controller; :meth:`reset` at the start of an episode, then
    :meth:`step` once per control period. Both take the period's measured biomarker ``z``
    (a float, NaN on a dropout) and its sensed LFP (``samples_per_period`` floats, NaN where
    missing) and return the command for the next period, mA (``(n_channels,)`` float64; the
    runtime's own array, rewritten by the next call: copy it to keep it).

    Built by :func:`neuromod.device.load_controller` from an exported artifact; ``params``
    holds the patient's arrays (see ``docs/device.md`` for each one).
    """

    def __init__(
        self,
        params: dict[str, Any],
        policy: NumpyPolicy,
        limits: StimulationLimits,
        *,
        dt_s: float,
        initial_ma: np.ndarray,
        shield_method: str = "closed_form",
        shield_fallback: str = "hold",
        action_map: dict[str, Any] | None = None,
        memory: bool = False,
    ) -> None:
        self.params = params
        self.policy = policy
        self.limits = limits
        self.dt_s = float(dt_s)
        self.n_channels = c = int(limits.n_channels)
        self.samples_per_period = int(params["samples_per_period"])
        # The patient's programmed window (None: none): the shield enforces its top, the
        # observation carries it, and a policy trained on fractions of it maps through it.
        self.program: tuple[list[float], list[float]] | None = None
        top = None
        if "program_upper_ma" in params:
            lo_p = [float(v) for v in np.asarray(params["program_lower_ma"], float).reshape(c)]
            top = np.asarray(params["program_upper_ma"], float).reshape(1, c)
            self.program = (lo_p, top[0].tolist())
            self.program_top = top
        self.shield = Shield(
            limits,
            self.dt_s,
            method=shield_method,
            fallback=shield_fallback,
            window_upper_ma=top,
        )
        kind = None if action_map is None else action_map.get("kind")
        if kind not in (None, WINDOW_FRACTION, FEASIBLE_BOX, BURST):
            raise ValueError(
                f"action_map kind {kind!r} is unknown (allowed: {WINDOW_FRACTION}, "
                f"{FEASIBLE_BOX}, {BURST})"
            )
        if self.program is not None and kind is None:
            raise ValueError(
                "a programmed patient needs a policy acting on fractions of the window or "
                "into the shield's box (manifest action_map)"
            )
        if self.program is None and kind == WINDOW_FRACTION:
            raise ValueError(
                "a policy acting on fractions of the window needs a programmed patient"
            )
        self._box = kind in (FEASIBLE_BOX, BURST)
        self._centre = "hold" if action_map is None else str(action_map.get("centre", "hold"))
        if self._centre not in CENTRES:
            raise ValueError(
                f"action_map centre {self._centre!r} is unknown (allowed: hold, middle, target)"
            )
        self._schedule: BurstSchedule | None = None
        if kind == BURST:
            self._schedule = BurstSchedule(BurstConfig(**action_map["burst"]), self.dt_s, c)
            self._detected_at = int(action_map["detected_index"])
            top = np.asarray(limits.upper_ma, float).reshape(1, c)
            self._burst_top = top if self.program is None else np.minimum(top, self.program_top)
        self._map_lower = (
            [float(v) for v in action_map["lower_ma"]] if kind == WINDOW_FRACTION else None
        )
        self.initial_ma = [float(v) for v in np.asarray(initial_ma, float).reshape(c)]
        self._lower = [float(v) for v in np.broadcast_to(limits.lower_ma, (c,))]
        self._upper_ma = [float(v) for v in np.broadcast_to(limits.upper_ma, (c,))]
        self.upper = [max(h, 1e-9) for h in self._upper_ma]
        # The level filter.
        self._lvl_const = [float(v) for v in params["level_const"]]
        self._lvl_x0 = [float(v) for v in params["level_x0"]]
        self._lvl_p0 = [float(v) for v in np.asarray(params["level_P0"], float).reshape(4)]
        self._lvl_gate = _gate(params["level_gate"])
        self._lvl_max_rej = int(params["level_max_rejections"])
        B = np.asarray(params["level_B"], float)
        if B.ndim != 2 or B.shape[0] != 2:
            raise ValueError(f"level_B must be (2, 1 + q), got {B.shape}")
        self._B = np.ascontiguousarray(B[None])  # (1, 2, 1 + q): numpy's product, as the stack
        self._inputs = np.zeros((1, B.shape[1], 1))
        self._inp_flat = self._inputs.reshape(-1)  # a view
        self._bu = np.empty((1, 2, 1))
        self._bu_flat = self._bu.reshape(2)  # a view: [b0, b1] of B [1, u_t, ...]
        # The rhythm filter.
        self._rh_const = [float(v) for v in params["rhythm_const"]]
        self._rh_x0 = [float(v) for v in params["rhythm_x0"]]
        self._rh_p0 = [float(v) for v in np.asarray(params["rhythm_P0"], float).reshape(4)]
        self._rh_gate = _gate(params["rhythm_gate"])
        self._rh_max_rej = int(params["rhythm_max_rejections"])
        self._rh_osc = is_oscillator(self._rh_const)  # the specialised step (bit for bit)
        self.level_off = float(params["level_off"])
        self.rhythm_off = float(params["rhythm_off"])
        self.detector = _Detector(params) if "det_sos" in params else None
        self._program_at = 6 + c + (0 if self.detector is None else 2 + len(self.detector.features))
        # The memory of its own delivery (neuromod.memory), after the programmed window.
        self.memory = bool(memory)
        self._memory_at = self._program_at + (0 if self.program is None else 2 * c)
        n_mem = len(MEMORY_DOSE_TAU_S) + 1 + (0 if self.detector is None else 2)
        self._dose_rates = [memory_rate(self.dt_s, tau) for tau in MEMORY_DOSE_TAU_S]
        self._det_rate_a = memory_rate(self.dt_s, MEMORY_DETECT_TAU_S)
        self._top_sum = max(float(np.sum(limits.upper_ma)), 1e-9)
        self.obs_dim = self._memory_at + (n_mem if self.memory else 0)
        if policy.obs_dim != self.obs_dim:
            raise ValueError(
                f"the policy takes {policy.obs_dim} observations, the controller makes "
                f"{self.obs_dim}"
            )
        want = c + 1 if kind == BURST else c
        if policy.n_channels != want:
            raise ValueError(
                f"the policy acts on {policy.n_channels} values, the controller takes {want}"
            )
        self._obs32 = np.zeros((1, self.obs_dim), np.float32)
        self._obs64 = np.zeros((1, self.obs_dim), np.float64)
        self._proposal = np.zeros((1, want))
        self._obs64_row, self._proposal_row = self._obs64[0], self._proposal[0]  # views
        self.command = np.zeros(c)
        self._used: list = []
        self.policy.reset(1)
        self.reset_state()

    # ---- state ------------------------------------------------------------------------
    def reset_state(self) -> None:
        """Back to the episode's start, before its first period: the filters at their
        priors, nothing applied, the shield's previous command at the initial one."""
        self._lvl = [*self._lvl_x0, *self._lvl_p0, 0]
        self._rh = [*self._rh_x0, *self._rh_p0, 0]
        self._inputs.fill(0.0)
        self._inputs[0, 0, 0] = 1.0
        self._applied = [0.0] * self.n_channels
        self._prev = list(self.initial_ma)
        self.fallback = 0
        self.override = 0
        self.used_biomarker = False
        self.level = self._lvl[0]
        self.level_var = self._lvl[2]
        self.amplitude = 0.0
        self.phase = 0.0
        if self.detector is not None:
            self.detector.reset()
        self._dose = [0.0] * len(MEMORY_DOSE_TAU_S)
        self._since_on = MEMORY_SINCE_CAP_PERIODS
        self._det_rate = 0.0
        self._since_onset = MEMORY_SINCE_CAP_PERIODS
        self._was_detected = False
        if self._schedule is not None:
            self._schedule.reset(1)  # no burst running, no refractory time

    def reset(self, z: float, lfp: Any) -> np.ndarray:
        """Start an episode with its first period's measurements; the first command."""
        self.reset_state()
        return self._period(z, lfp)

    def step(self, z: float, lfp: Any, applied: Any = None) -> np.ndarray:
        """One control period under the last command; the next command.

        ``applied``: the amplitude the stimulator reports it delivered during the period
        (``(n_channels,)`` mA), where that can differ from the last command; the estimate
        takes it as the period's input and the shield ramps from it (default: the last
        command, which the training stack's patients always receive). As the training
        stack's loop, the estimate reads a NaN there as 0 and clips to the window; the shield
        pins a channel with a non-finite report to its safe default (its fault handling)."""
        if applied is not None:
            u = [float(v) for v in np.asarray(applied, dtype=float).reshape(self.n_channels)]
            self._prev = list(u)
            lo, hi = self._lower, self._upper_ma
            self._applied = [min(max(0.0 if v != v else v, lo[j]), hi[j]) for j, v in enumerate(u)]
        return self._period(z, lfp)

    def _remember(self, u_tot: float, det: list | None) -> None:
        """One period of the memory (as :meth:`neuromod.loop.PatientLoop._memory_step`, in
        Python floats: the same operations in the same order) and its observation entries."""
        x = u_tot / self._top_sum
        dose = self._dose
        for k, a in enumerate(self._dose_rates):
            dose[k] = dose[k] + a * (x - dose[k])
        cap = MEMORY_SINCE_CAP_PERIODS
        self._since_on = 0.0 if u_tot > 0 else min(self._since_on + 1.0, cap)
        o, at = self._obs32[0], self._memory_at
        for k, v in enumerate(dose):
            o[at + k] = _bounded(v)
        at += len(dose)
        o[at] = _bounded(_since(self._since_on, self.dt_s))
        if det is not None:
            detected = det[0] != 0.0
            self._det_rate = self._det_rate + self._det_rate_a * (
                (1.0 if detected else 0.0) - self._det_rate
            )
            onset = detected and not self._was_detected
            self._was_detected = detected
            self._since_onset = 0.0 if onset else min(self._since_onset + 1.0, cap)
            o[at + 1] = _bounded(self._det_rate)
            o[at + 2] = _bounded(_since(self._since_onset, self.dt_s))

    @property
    def observation(self) -> np.ndarray:
        """The last observation the policy saw, ``(obs_dim,)`` float32 (a view)."""
        return self._obs32[0]

    # ---- one period -------------------------------------------------------------------
    def _period(self, z: float, lfp: Any) -> np.ndarray:
        c = self.n_channels
        applied = self._applied
        x = lfp.tolist() if isinstance(lfp, np.ndarray) else [float(v) for v in lfp]
        if len(x) != self.samples_per_period:
            raise ValueError(
                f"lfp: {len(x)} samples, expected {self.samples_per_period} per period"
            )
        # 1. Estimate. The level filter's input [1, u_t, u_{t-1}, ...], u the total applied.
        u_tot = sum(applied) if c < SUM_IN_ORDER_MAX else float(np.add.reduce(applied))
        f = self._inp_flat  # [1, u_t, u_{t-1}, ...]: shifted by one entry
        for j in range(len(f) - 1, 1, -1):
            f[j] = f[j - 1]
        f[1] = u_tot
        inp = self._inputs
        np.matmul(self._B, inp, out=self._bu)
        used = self._used
        used.clear()
        lvl = self._lvl
        filter2(
            lvl,
            self._lvl_const,
            (float(z),),
            self._bu_flat.tolist(),
            self._lvl_gate,
            self._lvl_max_rej,
            used,
        )
        self.used_biomarker = used[0]
        rh = self._rh
        if self._rh_osc:
            saved = rh[:]
            filter2_oscillator(rh, self._rh_const, x, self._rh_gate, self._rh_max_rej)
            if not math.isfinite(rh[0] + rh[1] + rh[2] + rh[3] + rh[4] + rh[5]):
                # A state driven non-finite (an absurd LFP value forced through the gate):
                # redo the period with the general step, whose inf * 0 = NaN it then shares.
                rh[:] = saved
                filter2(rh, self._rh_const, x, None, self._rh_gate, self._rh_max_rej)
        else:
            filter2(rh, self._rh_const, x, None, self._rh_gate, self._rh_max_rej)
        self.level, self.level_var = lvl[0], lvl[2]
        self.amplitude = float(np.hypot(rh[0], rh[1]))
        self.phase = float(np.arctan2(rh[1], rh[0]))  # numpy's, as the stack (not math's)
        # 2. Detect, blanked while stimulation is on.
        det = None
        if self.detector is not None:
            # The same sum as the estimate's input (the stack sums the same row twice).
            det = self.detector.step([math.nan] * len(x) if u_tot > 0 else x)
        # 3. Observe.
        off = self.level_off
        o = self._obs32[0]
        o[0] = _bounded(self.level / off)
        o[1] = _bounded(math.sqrt(max(self.level_var, 0.0)) / abs(off))
        o[2] = _bounded(self.amplitude / self.rhythm_off)
        o[3] = _bounded(math.cos(self.phase))
        o[4] = _bounded(math.sin(self.phase))
        upper = self.upper
        for j in range(c):
            o[5 + j] = _bounded(applied[j] / upper[j])
        o[5 + c] = 1.0 if self.used_biomarker else 0.0
        if det is not None:
            for j, v in enumerate(det):
                o[6 + c + j] = _bounded(v)
        if self.program is not None:
            at = self._program_at
            for j in range(c):
                o[at + j] = _bounded(self.program[0][j])
                o[at + c + j] = _bounded(self.program[1][j])
        if self.memory:
            self._remember(u_tot, det)
        # 4. Act (float32 observation, widened exactly).
        np.copyto(self._obs64, self._obs32)
        self.policy.act_row(self._obs64_row, self._proposal_row)
        proposal = self._proposal_row
        if self._map_lower is not None:
            # A fraction of the window: a_min + f (top - a_min), the top as observed.
            lo, row, top_at = self._map_lower, self._proposal_row, self._program_at + c
            obs64 = self._obs64_row
            for j in range(c):
                row[j] = lo[j] + row[j] * (obs64[top_at + j] - lo[j])
        elif self._box:
            # Into the box the shield allows from the previous command (0 holds), or a burst
            # decided at a detection and run at the stimulator's ramps.
            prev = np.array([self._prev], dtype=float)
            lo, hi = self.shield.bounds(prev)
            total = self.shield.limits.total_ma
            if self._schedule is None:
                cmd_row = box_command(
                    self._proposal, prev, lo, hi, total, self._centre, self.shield.window
                )
            else:
                detected = np.array([o[self._detected_at] > 0.5])
                target, _ = self._schedule.step(
                    detected, self._proposal, self._burst_top, np.asarray(self._lower, float)
                )
                cmd_row = within_bounds(target, lo, hi, total)
            proposal = cmd_row[0]
        # 5. Shield, from the previous command.
        u, self.fallback, self.override = self.shield.project_values(proposal.tolist(), self._prev)
        cmd = self.command
        for j in range(c):
            cmd[j] = u[j]
        self._prev = u
        self._applied = u
        return cmd


def _since(periods: float, dt_s: float) -> float:
    """:func:`neuromod.memory.since_entry` for one counter, in Python floats."""
    return min(periods * dt_s / MEMORY_SINCE_CAP_S, 1.0)


def _gate(v: Any) -> float | None:
    g = float(v)
    return None if math.isnan(g) else g
