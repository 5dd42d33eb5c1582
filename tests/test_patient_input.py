"""The guarantee at the patient's input: what the patient model receives breaks no limit.

The shield's float64 output is not what reaches the patient: the env's action dtype may round
it, and ramps are measured from what the patient last received. These tests drive the real
neuromodulation envs and record the argument of the patient model's own ``step``, then audit
it with the limits restated here (window, charge density, Shannon's k, total current, ramps
from the patient's previous input), independently of the shield and of ``safety.audit``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import neuromod.envs  # noqa: F401  (registers the tasks)
from neuromod.envs.neuromod_env import NeuromodVectorEnv
from safety import LimitsError, Shield, StimulationLimits, VectorShieldWrapper

TOL = 1e-9  # mA: the audit's slack, for rounding only


def audit(lim: StimulationLimits, dt: float, prev: np.ndarray, u: np.ndarray) -> dict[str, int]:
    """Rows of ``u`` (n, C) that break each limit, ramps judged from ``prev`` (n, C)."""
    u = np.asarray(u, dtype=np.float64)
    lo, top = np.asarray(lim.lower_ma), np.asarray(lim.amplitude_ma_max)
    pw_ms = np.broadcast_to(np.asarray(lim.pulse_width_us, float), lo.shape) * 1e-3
    area = np.broadcast_to(np.asarray(lim.contact_area_cm2, float), lo.shape)
    q = np.abs(u) * pw_ms
    d = q / area
    with np.errstate(divide="ignore"):
        k = np.where(
            q > 0, np.log10(np.maximum(d, 1e-300)) + np.log10(np.maximum(q, 1e-300)), -np.inf
        )
    up = np.broadcast_to(np.asarray(lim.ramp_up_ma_per_s, float), lo.shape) * dt
    down = np.broadcast_to(np.asarray(lim.ramp_down_ma_per_s, float), lo.shape) * dt
    # Absolute limits win over ramps (the documented precedence): a ramp is judged as far as
    # the window allows, and floors only where they fit under the cap.
    ceil = np.clip(prev + up, lo, lim.upper_ma)
    floor = np.clip(prev - down, lo, lim.upper_ma)
    fits = floor.sum(axis=1) <= lim.total_ma
    return {
        "not_finite": int(np.sum(~np.isfinite(u).all(axis=1))),
        "window": int(np.sum(((u < lo - TOL) | (u > top + TOL)).any(axis=1))),
        "charge_density": int(np.sum((d > lim.charge_density_limit_uc_cm2 + 1e-9).any(axis=1))),
        "shannon_k": int(np.sum((k > lim.shannon_k_limit + 1e-9).any(axis=1))),
        "total_current": int(np.sum(u.sum(axis=1) > lim.total_ma + TOL)),
        "ramp_up": int(np.sum((u > ceil + TOL).any(axis=1))),
        "ramp_down": int(np.sum(fits & (u < floor - TOL).any(axis=1))),
    }


class Received:
    """Records every argument of the patient model's ``step``: what the patient receives."""

    def __init__(self, loop) -> None:
        self.rows: list[np.ndarray] = []
        real = loop.patients.step

        def step(u, *a, **k):
            self.rows.append(np.array(u, dtype=np.float64, copy=True))
            return real(u, *a, **k)

        loop.patients.step = step


def _run_and_audit(env, lim, steps, proposals, initial) -> tuple[dict[str, int], int]:
    loop = env.unwrapped.loop
    got = Received(loop)
    env.reset(seed=0)
    prev = np.tile(initial, (env.num_envs, 1))
    total = dict.fromkeys(audit(lim, loop.dt_s, prev, prev), 0)
    for t in range(steps):
        env.step(proposals(t))
        u = got.rows[-1]
        for key, v in audit(lim, loop.dt_s, prev, u).items():
            total[key] += v
        prev = u
    return total, steps * env.num_envs


@pytest.mark.parametrize("action_dtype", ["float32", "float64"])
def test_the_issue_case_three_channels_under_a_cap_break_nothing_at_the_patient(action_dtype):
    # LinearBiomarker-v0, 3 channels, a 2.9 mA cap: the float32 cast once gave 120 cap and
    # 1,823 ramp breaches at the patient in 3,000 steps while the shield's record said 0.
    kw = {"n_channels": 3, "amplitude_ma": (0.0, 3.0), "total_current_ma": 2.9}
    kw["ramp_up_ma_per_s"], kw["ramp_down_ma_per_s"] = 5.0, 10.0
    env = gym.make_vec(
        "neuromod/LinearBiomarker-v0",
        num_envs=4,
        vectorization_mode="vector_entry_point",
        limits=kw,
        calibration_s=8.0,
        episode_s=1e6,
        action_dtype=action_dtype,
    )
    lim = env.unwrapped.loop.limits
    rng = np.random.default_rng(0)
    counts, n = _run_and_audit(
        env, lim, 750, lambda t: rng.uniform(-0.5, 3.5, (4, 3)), np.asarray(lim.safe_default)
    )
    assert n == 3000 and counts == dict.fromkeys(counts, 0), counts


def test_the_default_action_space_is_float64_so_the_patient_gets_the_shields_command():
    env = gym.make("neuromod/LinearBiomarker-v0", calibration_s=8.0)
    assert env.action_space.dtype == np.float64
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.3]))
    step = env.unwrapped.loop.limits.ramp_up[0] * env.unwrapped.dt  # 5 mA/s for 20 ms
    assert info["applied_ma"][0] == info["shield"]["applied"][0] == step


# ---- the property: random limits, channel counts, caps, dtypes and proposals ------------

_BASES: dict[int, NeuromodVectorEnv] = {}
N_ENVS = 32


def _base(n_channels: int) -> NeuromodVectorEnv:
    """A real cohort of linear-model patients per channel count (calibration is the slow
    part, so it is built once); each example puts its own shield in front of it."""
    if n_channels not in _BASES:
        _BASES[n_channels] = NeuromodVectorEnv(
            num_envs=N_ENVS,
            model="linear",
            limits=StimulationLimits(n_channels=n_channels, amplitude_ma=(0.0, 3.0)),
            calibration_s=4.0,
            episode_s=1e6,
        )
    return _BASES[n_channels]


WILD = st.one_of(
    st.floats(-1.0, 4.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e17, 5e-324, 2.3, 0.1]),
    st.floats(allow_nan=True, allow_infinity=True),
)


@st.composite
def shielded_cohorts(draw):
    c = draw(st.sampled_from([1, 2, 3, 5]))
    # At most one degenerate window ([2.3, 2.3] holds no float32), in about 1 example of 6,
    # so most examples run (a degenerate window under float16/32 is refused up front).
    degenerate = draw(st.sampled_from([None] * 5 + list(range(c))[:1]))
    windows = []
    for ch in range(c):
        lo = draw(st.floats(0.0, 1.5))
        if ch == degenerate:
            lo = hi = draw(st.sampled_from([2.3, 0.1, lo]))
        elif draw(st.sampled_from(["room", "room", "room", "to_top"])) == "room":
            hi = lo + draw(st.floats(0.05, 3.0 - lo))
        else:
            hi = 3.0
        windows.append((lo, hi))
    low_sum, high_sum = sum(w[0] for w in windows), sum(w[1] for w in windows)
    cap_kind = draw(
        st.sampled_from(["between", "between", "between", "none", "above", "at_minima"])
    )
    cap = {
        "none": None,
        "between": low_sum + draw(st.floats(0.05, 0.95)) * (high_sum - low_sum),
        "above": high_sum + 0.5,
        "at_minima": low_sum,
    }[cap_kind]
    lim = StimulationLimits(
        n_channels=c,
        amplitude_ma=windows,
        total_current_ma=cap,
        ramp_up_ma_per_s=draw(st.floats(0.5, 60.0)),
        ramp_down_ma_per_s=draw(st.floats(0.5, 60.0)),
    )
    return (
        lim,
        draw(st.sampled_from(["float32", "float64", "float16"])),
        draw(st.sampled_from([np.float64, np.float32, np.float16])),
    )


def test_what_every_patient_receives_breaks_no_limit_over_1e5_steps():
    seen = {"patient_steps": 0, "refused": 0, "examples": 0}

    @settings(
        max_examples=56,
        deadline=None,
        derandomize=True,
        database=None,  # the same examples on every machine, CI's clean clone included
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(case=shielded_cohorts(), data=st.data())
    def check(case, data):
        lim, action_dtype, proposal_dtype = case
        base = _base(lim.n_channels)
        base.single_action_space = spaces.Box(0.0, 3.0, (lim.n_channels,), dtype=action_dtype)
        try:
            env = VectorShieldWrapper(base, Shield(lim, base.dt))
        except LimitsError as err:
            # Only a dtype that cannot carry a command inside the limits may refuse, and it
            # says so at construction; float64 carries every window.
            assert action_dtype != "float64" and action_dtype in str(err)
            seen["refused"] += 1
            return
        rows = data.draw(
            st.lists(
                st.lists(
                    st.lists(WILD, min_size=lim.n_channels, max_size=lim.n_channels),
                    min_size=N_ENVS,
                    max_size=N_ENVS,
                ),
                min_size=8,
                max_size=8,
            )
        )
        with np.errstate(over="ignore", invalid="ignore"):
            pool = [np.asarray(r, dtype=np.float64).astype(proposal_dtype) for r in rows]
        rng = np.random.default_rng(seen["examples"])
        seen["examples"] += 1

        def proposals(t):  # drawn rows, mixed with in-range noise so ramps and caps bind
            if t % 4 == 0:
                return pool[(t // 4) % len(pool)]
            return rng.uniform(-0.5, 3.5, (N_ENVS, lim.n_channels)).astype(proposal_dtype)

        counts, n = _run_and_audit(env, lim, 100, proposals, env.previous_ma[0])
        assert counts == dict.fromkeys(counts, 0), (counts, lim, action_dtype)
        seen["patient_steps"] += n

    check()
    assert seen["patient_steps"] >= 100_000, seen
    assert seen["refused"] <= seen["examples"] / 2, seen  # refusals are the exception


def test_a_dtype_that_cannot_carry_a_window_is_refused_at_construction():
    lim = StimulationLimits(amplitude_ma=(2.3, 2.3))  # no float32 lies in [2.3, 2.3]
    base = _base(1)
    base.single_action_space = spaces.Box(0.0, 3.0, (1,), dtype=np.float32)
    with pytest.raises(LimitsError) as err:
        VectorShieldWrapper(base, Shield(lim, base.dt))
    assert err.value.field == "amplitude_ma" and "float32" in str(err.value)
    base.single_action_space = spaces.Box(0.0, 3.0, (1,), dtype=np.float64)
    env = VectorShieldWrapper(base, Shield(lim, base.dt))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.full((N_ENVS, 1), 1.0))
    assert np.all(info["applied_ma"] == 2.3)
