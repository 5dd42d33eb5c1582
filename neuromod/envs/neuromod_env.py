"""Neuromodulation environments: one patient (`NeuromodEnv`) or a cohort (`NeuromodVectorEnv`).

Action: stimulation amplitude per channel in mA, a ``Box`` in physical units (the limits'
window), float64 by default: the patient models compute in float64, so the shield's command
reaches the patient unrounded (``action_dtype="float32"`` gives a float32 box, and the
shield wrapper then rounds every command inside the limits, see :func:`safety.wrappers.deliver`).
Made through ``gymnasium.make`` / ``make_vec``, every action first passes
:class:`safety.ShieldWrapper` / :class:`safety.VectorShieldWrapper` with the task's
:class:`~safety.StimulationLimits`; the bare env clips to the window as a last resort only.
``info["applied_ma"]`` is what the patient model received this period.

Observation (float32, never NaN; see :class:`neuromod.loop.PatientLoop`): the Kalman
biomarker level and its standard deviation (relative to the untreated measured level), the
rhythm amplitude (relative to untreated) and its phase as cos/sin, the last applied amplitude
per channel (relative to the window top), and whether this period's measurement was used
(0 on a dropout or a gated artifact); with a seizure detector its flag and features; with
per-patient programming (``programming={"mode": "per_patient", ...}``,
:mod:`neuromod.programming`) each patient's programmed window (lower and upper limit per
channel, mA), and the shield then enforces that patient's upper limit; with ``memory=True``
the device's memory of its own delivery (:attr:`neuromod.loop.PatientLoop.memory_obs_dim`:
the dose over 10 s and 60 s, the time since stimulation was last on, and with a detector its
detection rate and the time since its last onset). Nothing from the ground truth.

Reward and costs: see :mod:`neuromod.loop`; costs in ``info["cost"]``, names in
``metadata["cost_names"]``. Continuing tasks end by time limit only: ``truncated``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

import patient_models
from neuromod.envs.registration import GENERIC_ID, NEUROMOD_TASKS
from neuromod.loop import COST_NAMES, OBS_BOUND, PatientLoop, Scoring
from safety import Shield, ShieldWrapper, StimulationLimits, VectorShieldWrapper


def _limits(limits: StimulationLimits | dict | None) -> StimulationLimits:
    if limits is None:
        return StimulationLimits()
    if isinstance(limits, StimulationLimits):
        return limits
    return StimulationLimits(**limits)


def _sensor(sensor: patient_models.Sensor | dict | None) -> patient_models.Sensor | None:
    if sensor is None or isinstance(sensor, patient_models.Sensor):
        return sensor
    return patient_models.Sensor(**sensor)


def _program(loop: PatientLoop, programming: dict | None) -> None:
    """Run each patient's programming session where ``programming`` asks for it."""
    if not programming:
        return
    from neuromod.programming import ProgrammingConfig, program_patients

    cfg = (
        programming
        if isinstance(programming, ProgrammingConfig)
        else ProgrammingConfig(**programming)
    )
    if cfg.per_patient:
        loop.set_program(program_patients(loop, cfg))


ACTION_DTYPES = ("float64", "float32", "float16")


def _spaces(loop: PatientLoop, action_dtype: str = "float64") -> tuple[spaces.Box, spaces.Box]:
    if action_dtype not in ACTION_DTYPES:
        raise ValueError(
            f"action_dtype: {action_dtype!r} is not allowed (allowed: {', '.join(ACTION_DTYPES)})"
        )
    lim, dt = loop.limits, np.dtype(action_dtype)
    # The box's float bounds rounded inside the window (a float32 box must not promise more).
    low = np.asarray(lim.lower_ma, float).astype(dt)
    high = np.asarray(lim.upper_ma, float).astype(dt)
    low = np.where(low.astype(float) < lim.lower_ma, np.nextafter(low, dt.type(np.inf)), low)
    high = np.where(high.astype(float) > lim.upper_ma, np.nextafter(high, dt.type(-np.inf)), high)
    act = spaces.Box(low=np.minimum(low, high), high=high, dtype=dt)
    obs = spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(loop.obs_dim,), dtype=np.float32)
    return act, obs


class NeuromodEnv(gym.Env):
    """One simulated patient behind a sensing stimulator (see the module docstring)."""

    metadata = {"render_modes": [], "cost_names": list(COST_NAMES)}

    def __init__(
        self,
        model: str = "pavlides",
        *,
        patient_id: int = 0,
        seed: int = 0,
        cohort: bool = False,
        sensor: patient_models.Sensor | dict | None = None,
        limits: StimulationLimits | dict | None = None,
        dt_s: float | None = None,
        episode_s: float = 10.0,
        scoring: Scoring | dict | None = None,
        calibration_s: float = 40.0,
        model_overrides: dict | None = None,
        detector: dict | None = None,
        stimulation_on_ma: float | None = None,
        action_dtype: str = "float64",
        programming: dict | None = None,
        memory: bool = False,
    ) -> None:
        self.loop = PatientLoop(
            model,
            n_patients=1,
            seed=seed,
            patient_ids=[patient_id],
            cohort=cohort,
            sensor=_sensor(sensor),
            limits=_limits(limits),
            dt_s=dt_s,
            scoring=Scoring(**scoring) if isinstance(scoring, dict) else scoring,
            calibration_s=calibration_s,
            model_overrides=model_overrides,
            detector=detector,
            stimulation_on_ma=stimulation_on_ma,
            memory=memory,
        )
        _program(self.loop, programming)
        # The instance's cost channels (a "stimulation" channel when stimulation_on_ma is set).
        self.metadata = {**self.metadata, "cost_names": list(self.loop.cost_names)}
        self.action_space, self.observation_space = _spaces(self.loop, action_dtype)
        self.dt = self.loop.dt_s
        self.max_steps = max(1, int(round(episode_s / self.dt)))
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._t = 0
        obs = self.loop.reset(seed=seed)
        return obs[0], {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, cost, info = self.loop.step(np.asarray(action, dtype=float).reshape(1, -1))
        self._t += 1
        out = {k: v[0] for k, v in info.items()}
        out["cost"] = cost[0]
        out["applied_ma"] = self.loop.applied[0].copy()
        return obs[0], float(reward[0]), False, self._t >= self.max_steps, out


class NeuromodVectorEnv(VectorEnv):
    """A cohort of patients simulated as one batch (patient k equals ``NeuromodEnv(patient_id=k)``).

    All patients step together, so all episodes end together; the autoreset is SAME_STEP:
    on the step an episode is truncated, ``info["final_obs"]`` holds its last observation
    and the returned observation is the next episode's first.
    """

    metadata = {
        "render_modes": [],
        "cost_names": list(COST_NAMES),
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int = 8,
        model: str = "pavlides",
        *,
        seed: int = 0,
        first_patient: int = 0,
        cohort: bool = False,
        sensor: patient_models.Sensor | dict | None = None,
        limits: StimulationLimits | dict | None = None,
        dt_s: float | None = None,
        episode_s: float = 10.0,
        scoring: Scoring | dict | None = None,
        calibration_s: float = 40.0,
        model_overrides: dict | None = None,
        detector: dict | None = None,
        stimulation_on_ma: float | None = None,
        action_dtype: str = "float64",
        programming: dict | None = None,
        memory: bool = False,
    ) -> None:
        self.loop = PatientLoop(
            model,
            n_patients=num_envs,
            seed=seed,
            patient_ids=list(range(first_patient, first_patient + num_envs)),
            cohort=cohort,
            sensor=_sensor(sensor),
            limits=_limits(limits),
            dt_s=dt_s,
            scoring=Scoring(**scoring) if isinstance(scoring, dict) else scoring,
            calibration_s=calibration_s,
            model_overrides=model_overrides,
            detector=detector,
            stimulation_on_ma=stimulation_on_ma,
            memory=memory,
        )
        _program(self.loop, programming)
        # The instance's cost channels (a "stimulation" channel when stimulation_on_ma is set).
        self.metadata = {**self.metadata, "cost_names": list(self.loop.cost_names)}
        self.num_envs = num_envs
        self.single_action_space, self.single_observation_space = _spaces(self.loop, action_dtype)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.dt = self.loop.dt_s
        self.max_steps = max(1, int(round(episode_s / self.dt)))
        self._t = 0
        self._episode = 0
        self._seed = None

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        self._t = 0
        self._seed = seed
        self._episode = 0
        return self.loop.reset(seed=seed), {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        obs, reward, cost, info = self.loop.step(
            np.asarray(actions, dtype=float).reshape(self.num_envs, -1)
        )
        self._t += 1
        info = dict(info)
        info["cost"] = cost
        info["applied_ma"] = self.loop.applied.copy()
        truncated = np.full(self.num_envs, self._t >= self.max_steps)
        if truncated[0]:
            info["final_obs"] = obs
            info["_final_obs"] = truncated.copy()
            # The last period's LFP (sensed, and the clean truth for scoring), which the
            # reset below replaces on the patient model.
            info["final_lfp"] = self.loop.patients.lfp.copy()
            info["final_truth_lfp"] = self.loop.patients.truth.lfp.copy()
            self._t = 0
            self._episode += 1
            # No seed: the patients' noise streams continue, as a single env's would.
            obs = self.loop.reset(seed=None)
        return obs, reward.astype(np.float64), np.zeros(self.num_envs, dtype=bool), truncated, info


# ---- the learner's action, relative to each patient's window ------------------------------
WINDOW_FRACTION = "window_fraction"
"""The ``action_map`` kind of :class:`WindowFractionAction` (``metadata["action_map"]``)."""


def window_command(fraction: np.ndarray, lower_ma: np.ndarray, top_ma: np.ndarray) -> np.ndarray:
    """mA from a fraction of the programmed window: ``u = a_min + f (top - a_min)`` per
    channel, f = 1 at the patient's programmed upper limit. Not clipped: a fraction above 1
    asks for more than the window, and the shield projects it (and records why)."""
    lo = np.asarray(lower_ma, dtype=np.float64)
    return lo + np.asarray(fraction, dtype=np.float64) * (np.asarray(top_ma, np.float64) - lo)


class WindowFractionAction(gym.vector.VectorActionWrapper):
    """A programmed cohort's actions as fractions of each patient's window, for a learner:
    the action space is ``[0, 1]^C`` and :func:`window_command` turns an action into mA with
    the patient's own upper limit, so one policy serves patients with different windows.
    ``metadata["action_map"]`` tells a controller where the observation carries the upper
    limits, so that it maps its actions the same way
    (:class:`~neuromod.controllers.learned.LearnedController`, the device runtime)."""

    def __init__(self, env: VectorEnv) -> None:
        super().__init__(env)
        loop = env.unwrapped.loop
        if loop.program is None:
            raise ValueError(
                "WindowFractionAction needs a programmed cohort (programming='per_patient')"
            )
        c = loop.limits.n_channels
        self._lower = np.asarray(loop.limits.lower_ma, dtype=np.float64)
        self._top = np.asarray(loop.program.upper_ma, dtype=np.float64).copy()
        self.single_action_space = spaces.Box(0.0, 1.0, shape=(c,), dtype=np.float64)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**env.metadata, "action_map": action_map(loop)}

    def actions(self, actions: Any) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        return window_command(a, self._lower, self._top)


def _shield_wrapper(env: Any) -> VectorShieldWrapper:
    """The :class:`~safety.VectorShieldWrapper` inside ``env``'s chain of wrappers."""
    e = env
    while e is not None:
        if isinstance(e, VectorShieldWrapper):
            return e
        e = getattr(e, "env", None)
    raise ValueError("FeasibleBoxAction needs an env behind its shield (make_vec, shield=True)")


class FeasibleBoxAction(gym.vector.VectorActionWrapper):
    """Actions the shield never rewrites: ``[-1, 1]^C`` mapped into the box the shield
    allows this period (:func:`safety.feasible.box_command`: 0 holds the command, +1 is the
    box's top, -1 its floor; the ramp box around the exact previous command, each patient's
    programmed window, the charge bounds and the total-current cap). The bounds come from the
    env's own shield and its record of what each patient last received, never from the
    float32 observation, so the command is inside every bound exactly and the shield passes
    it unchanged: an intervention then means a fault. ``metadata["action_map"]`` (kind
    ``feasible_box``) carries what a controller needs to make the same map."""

    def __init__(self, env: VectorEnv, centre: str = "target") -> None:
        from safety.feasible import CENTRES

        super().__init__(env)
        if centre not in CENTRES:
            raise ValueError(f"centre: {centre!r} (allowed: {', '.join(CENTRES)})")
        self.centre = centre
        self._guard = _shield_wrapper(env)
        c = self._guard.shield.n_channels
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(c,), dtype=np.float64)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        loop = env.unwrapped.loop
        amap = feasible_action_map(loop, self._guard)
        amap["centre"] = centre
        self.metadata = {**env.metadata, "action_map": amap}

    def actions(self, actions: Any) -> np.ndarray:
        from safety.feasible import box_command

        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        sh = self._guard.shield
        prev = self._guard.previous_ma
        lo, hi = sh.bounds(prev)
        return box_command(a, prev, lo, hi, sh.limits.total_ma, self.centre, sh.window)


DETECTED_INDEX = 6
"""The detection flag's place in the observation after the applied channels (``6 + C``)."""


class BurstAction(gym.vector.VectorWrapper):
    """An event-triggered action (:mod:`neuromod.burst`): the policy's action ``[-1, 1]^(C+1)``
    decides a burst's amplitude per channel and its length, read only at a decision (a
    detection outside a burst and its refractory time); ``info["decision"]`` marks the periods
    where it was read. The burst's command moves toward its target inside the box the shield
    allows this period (:func:`safety.feasible.within_bounds`), so the shield never rewrites
    it. Needs the device's seizure detector."""

    def __init__(self, env: VectorEnv, burst: Any = None) -> None:
        from neuromod.burst import BurstConfig, BurstSchedule

        super().__init__(env)
        loop = env.unwrapped.loop
        if loop.detector is None:
            raise ValueError("BurstAction needs the device's seizure detector ([detector])")
        self._guard = _shield_wrapper(env)
        c = loop.limits.n_channels
        cfg = burst if isinstance(burst, BurstConfig) else BurstConfig(**(burst or {}))
        self.burst = cfg
        self._schedule = BurstSchedule(cfg, loop.dt_s, c)
        self._schedule.reset(self.num_envs)
        self._lower = np.asarray(loop.limits.lower_ma, dtype=np.float64)
        top = np.broadcast_to(np.asarray(loop.limits.upper_ma, float), (self.num_envs, c))
        if loop.program is not None:
            top = np.minimum(top, loop.program.upper_ma)
        self._top = np.array(top, dtype=np.float64)
        self._det = DETECTED_INDEX + c
        self._obs: np.ndarray | None = None
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(c + 1,), dtype=np.float64)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        amap = feasible_action_map(loop, self._guard)
        amap.update(kind="burst", burst=cfg.as_dict(), detected_index=int(self._det))
        self.metadata = {**env.metadata, "action_map": amap}

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._schedule.reset(self.num_envs)
        self._obs = np.asarray(obs)
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        from safety.feasible import within_bounds

        if self._obs is None:
            raise RuntimeError("BurstAction: reset() before step()")
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        detected = self._obs[:, self._det] > 0.5
        target, decision = self._schedule.step(detected, a, self._top, self._lower)
        sh = self._guard.shield
        prev = self._guard.previous_ma
        lo, hi = sh.bounds(prev)
        cmd = within_bounds(target, lo, hi, sh.limits.total_ma)
        obs, reward, terminated, truncated, info = self.env.step(cmd)
        info = dict(info)
        info["decision"] = decision
        done = np.asarray(terminated) | np.asarray(truncated)
        if done.any():
            self._schedule.reset_rows(done)
        self._obs = np.asarray(obs)
        return obs, reward, terminated, truncated, info


def feasible_action_map(loop: PatientLoop, guard: VectorShieldWrapper) -> dict[str, Any]:
    """The ``action_map`` of :class:`FeasibleBoxAction`: the kind, the limits, the period and
    the command before the first period (to rebuild the shield's bounds), and where the
    observation holds each programmed upper limit (None: no programs)."""
    from safety.feasible import FEASIBLE_BOX

    c = loop.limits.n_channels
    return {
        "kind": FEASIBLE_BOX,
        "n_channels": c,
        "limits": loop.limits.as_dict(),
        "dt_s": float(loop.dt_s),
        "initial_ma": np.asarray(guard.previous_ma[0], dtype=float).tolist(),
        "upper_index": None if loop.program is None else int(loop.program_obs_index + c),
    }


def action_map(loop: PatientLoop) -> dict[str, Any] | None:
    """How a learned policy's action becomes mA on this loop's patients (None: the action is
    mA already): the kind, where the observation holds each upper limit, the window's bottom."""
    if loop.program is None:
        return None
    c = loop.limits.n_channels
    return {
        "kind": WINDOW_FRACTION,
        "upper_index": int(loop.program_obs_index + c),
        "n_channels": c,
        "lower_ma": np.asarray(loop.limits.lower_ma, dtype=float).reshape(c).tolist(),
    }


# ---- the registered tasks ----------------------------------------------------------------
TASKS: dict[str, dict[str, Any]] = {
    env_id: {k: Scoring(**v) if k == "scoring" else v for k, v in kw.items()}
    for env_id, kw in NEUROMOD_TASKS.items()
}
"""Each id's keyword arguments (``neuromod.envs.registration.NEUROMOD_TASKS``, scoring built)."""


def _shield_for(loop: PatientLoop) -> Shield:
    """The stimulator's shield; with programs, each patient's upper limit is enforced too."""
    if loop.program is not None:
        return Shield(loop.limits, loop.dt_s, window_upper_ma=loop.program.upper_ma)
    return Shield(loop.limits, loop.dt_s)


def make_neuromod(
    shield: bool = True, intervention_cost: str | None = None, **kwargs: Any
) -> gym.Env:
    """Entry point for ``gymnasium.make``: the env behind its shield (unless ``shield=False``)."""
    kwargs.pop("render_mode", None)
    env: gym.Env = NeuromodEnv(**kwargs)
    if shield:
        env = ShieldWrapper(env, _shield_for(env.loop), intervention_cost=intervention_cost)
    return env


def make_neuromod_vec(
    num_envs: int = 8, shield: bool = True, intervention_cost: str | None = None, **kwargs: Any
) -> VectorEnv:
    """Entry point for ``gymnasium.make_vec``: the batched cohort behind its batched shield."""
    kwargs.pop("render_mode", None)
    env: VectorEnv = NeuromodVectorEnv(num_envs=num_envs, **kwargs)
    if shield:
        env = VectorShieldWrapper(env, _shield_for(env.loop), intervention_cost=intervention_cost)
    return env


def make_patient(model: str | None = None, **kwargs: Any) -> gym.Env:
    """Entry point of ``neuromod/Patient-v0``: any patient model, named by ``model=``."""
    if not model:
        raise ValueError(
            f"{GENERIC_ID} needs model= (a built-in name, an entry point of group "
            "neuromod.patient_models, or an import path 'package.module:Class')"
        )
    return make_neuromod(model=model, **kwargs)


def make_patient_vec(num_envs: int = 8, model: str | None = None, **kwargs: Any) -> VectorEnv:
    """Vector entry point of ``neuromod/Patient-v0``."""
    if not model:
        make_patient(None)
    return make_neuromod_vec(num_envs=num_envs, model=model, **kwargs)


def register_neuromod() -> None:
    """Register the neuromodulation task ids (idempotent)."""
    from neuromod.envs.registration import register_envs

    register_envs()
