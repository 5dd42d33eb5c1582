"""Programming like a clinic: each patient's session, their window enforced for every
controller, the clinical settings taken from the program, the window in the observation."""

import json

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rich.console import Console

import neuromod.envs  # noqa: F401  (registers the ids)
from neuromod.controllers import make_controller
from neuromod.envs.neuromod_env import WindowFractionAction, window_command
from neuromod.loop import PatientLoop
from neuromod.programming import Program, ProgrammingConfig, isotonic, program_patients
from safety import Shield, StimulationLimits
from safety.audit import count_violations

LIMITS = StimulationLimits(amplitude_ma=(0.0, 3.0), ramp_up_ma_per_s=10.0, ramp_down_ma_per_s=10.0)
# Short holds keep the tests quick; the titration logic is the same at any length.
FAST = dict(mode="per_patient", hold_s=3.0, record_s=4.0, settle_s=1.0, report_delay_s=1.0)


def loop(n: int = 6, seed: int = 0, ids: list[int] | None = None, model: str = "pavlides"):
    return PatientLoop(
        model,
        n_patients=n,
        patient_ids=ids,
        seed=seed,
        cohort=True,
        limits=LIMITS,
        calibration_s=10.0,
    )


@pytest.fixture(scope="module")
def programmed():
    lp = loop()
    cfg = ProgrammingConfig(**FAST, miss_probability=0.0)
    return lp, cfg, program_patients(lp, cfg)


def test_the_upper_limit_is_never_above_a_threshold_and_within_a_step_plus_the_margin(programmed):
    lp, cfg, prog = programmed
    theta = lp.patients.side_effect_threshold_ma
    upper = prog.upper_ma[:, 0]
    assert np.all(upper <= theta), (upper, theta)
    assert np.all(theta - upper <= cfg.step_ma + cfg.margin_ma + 1e-9), (upper, theta)
    # The side effect was found where it is: the lowest level reported lies above theta,
    # within one step of it.
    se = prog.side_effect_ma[:, 0]
    assert np.all(se > theta) and np.all(se - theta <= cfg.step_ma + 1e-9)


def test_the_settings_are_ordered_inside_the_window(programmed):
    _, _, p = programmed
    assert np.all(p.lower_ma >= 0) and np.all(p.lower_ma <= p.cdbs_ma)
    assert np.all(p.cdbs_ma <= p.upper_ma) and np.all(p.upper_ma <= 3.0)
    assert np.all(p.dual_lower < p.dual_upper)
    assert np.all(p.single_threshold > 0) and np.all(p.pi_setpoint > 0)
    # Every value the observation will carry is a float32 exactly.
    for a in (p.lower_ma, p.upper_ma, p.cdbs_ma):
        assert np.array_equal(a.astype(np.float32).astype(np.float64), a)
    rec = p.record(0)
    json.dumps(rec)  # plain JSON
    assert rec["steps"] == len(rec["titration"]["amplitudes_ma"]) > 3
    assert rec["window_ma"][0][1] == p.upper_ma[0, 0] and rec["session_s"] > 0


def test_every_step_of_the_session_is_inside_the_stimulators_limits(monkeypatch):
    lp = loop(n=3)
    sent = []
    real = lp.step

    def spy(u):
        sent.append(np.array(u, float))
        return real(u)

    monkeypatch.setattr(lp, "step", spy)
    program_patients(lp, ProgrammingConfig(**FAST, miss_probability=0.3))
    prev = np.zeros((3, 1))
    assert len(sent) > 100
    for u in sent:
        v = count_violations(LIMITS, lp.dt_s, prev, u)
        assert v["total"] == 0, v
        prev = u


def test_a_patient_is_programmed_the_same_alone_or_in_a_batch_and_with_the_same_seed():
    cfg = ProgrammingConfig(**FAST, miss_probability=0.2)
    batch = program_patients(loop(n=3), cfg)
    alone = program_patients(loop(n=1, ids=[2]), cfg)
    again = program_patients(loop(n=3), cfg)
    for k in ("upper_ma", "cdbs_ma", "lower_ma", "dual_lower", "dual_upper", "single_threshold"):
        assert np.array_equal(getattr(batch, k)[2], getattr(alone, k)[0]), k
        assert np.array_equal(getattr(batch, k), getattr(again, k)), k


@pytest.mark.parametrize(
    "misses",
    [[True], [True, False, True]],
    ids=["ascent missed", "ascent and descent missed"],
)
def test_missed_answers_are_caught_by_the_descent_and_the_check_at_the_upper_limit(misses):
    """Each patient's answers to the side effects they felt are lost where ``misses`` says
    (in order): a miss in the ascent is caught by the descent; one in the descent too, by
    the check at the upper limit."""
    lp = loop(n=4)
    asked = dict.fromkeys(range(4), 0)

    def answer(i: int, felt: bool) -> bool:
        j = asked[i]
        asked[i] += 1
        return not (j < len(misses) and misses[j])

    cfg = ProgrammingConfig(**FAST, miss_probability=0.0)
    prog = program_patients(lp, cfg, answer=answer)
    theta = lp.patients.side_effect_threshold_ma
    assert np.all(prog.upper_ma[:, 0] <= theta), (prog.upper_ma[:, 0], theta)
    assert np.all(theta - prog.upper_ma[:, 0] <= cfg.step_ma + cfg.margin_ma + 1e-9)
    checks = [[h for h in holds if h["phase"] == "at_upper"] for holds in prog.holds]
    assert all(c and not c[-1]["reported"] for c in checks)
    caught = [any(h["reported"] for h in c) for c in checks]
    if len(misses) == 1:  # the descent found it: the check at the limit had nothing to find
        assert not any(caught)
    else:  # where the missed level lay above the limit so set, the check found it
        assert any(caught)


def test_isotonic_is_the_closest_non_decreasing_fit():
    assert isotonic([0.1, 0.3, 0.2, 0.5]) == pytest.approx([0.1, 0.25, 0.25, 0.5])
    assert isotonic([3.0, 2.0, 1.0]) == pytest.approx([2.0, 2.0, 2.0])
    assert isotonic([]) == []


def test_the_program_round_trips_through_json(programmed):
    _, _, p = programmed
    q = Program.from_dict(json.loads(json.dumps(p.to_dict())))
    for k in ("upper_ma", "lower_ma", "cdbs_ma", "side_effect_ma", "dual_lower", "pi_setpoint"):
        assert np.array_equal(getattr(p, k), getattr(q, k)), k
    sub = p.take([2, 0])
    assert sub.patient_ids == [p.patient_ids[2], p.patient_ids[0]]
    assert np.array_equal(sub.upper_ma[1], p.upper_ma[0])


# ---- the window, enforced ---------------------------------------------------------------------
def programmed_env(n: int = 3):
    return gym.make_vec(
        "neuromod/ParkinsonBeta-v0",
        num_envs=n,
        limits=dict(amplitude_ma=[0.0, 3.0], ramp_up_ma_per_s=10.0, ramp_down_ma_per_s=10.0),
        calibration_s=10.0,
        cohort=True,
        programming={**FAST, "miss_probability": 0.0},
    )


@pytest.fixture(scope="module")
def env():
    e = programmed_env()
    yield e
    e.close()


def test_a_proposal_above_the_window_reaches_the_patient_as_its_top_and_is_recorded(env):
    loop_ = env.unwrapped.loop
    top = loop_.program.upper_ma
    env.reset(seed=5)
    for _ in range(60):
        _, _, _, _, info = env.step(np.full((3, 1), 3.0))
        applied = info["applied_ma"]
        assert np.all(applied <= top + 1e-12)
        assert np.all(info["shield"]["intervened"])
    assert np.array_equal(applied, top)  # after the ramp: exactly the programmed top
    names = ("projection", "amplitude_max")
    from safety.shield import CONSTRAINTS, REASONS

    assert np.all(info["shield"]["reasons"][:, REASONS.index(names[0])])
    assert np.all(info["shield"]["active"][:, CONSTRAINTS.index(names[1])])


def test_the_observation_carries_each_patients_window(env):
    loop_ = env.unwrapped.loop
    p, i, c = loop_.program, loop_.program_obs_index, 1
    obs, _ = env.reset(seed=1)
    assert obs.shape[1] == loop_.obs_dim == 6 + c + 2 * c
    assert np.array_equal(obs[:, i : i + c].astype(float), p.lower_ma)
    assert np.array_equal(obs[:, i + c : i + 2 * c].astype(float), p.upper_ma)


def test_the_clinical_baselines_take_their_settings_from_the_program(env):
    loop_ = env.unwrapped.loop
    p = loop_.program
    kw = dict(limits=loop_.limits, dt_s=loop_.dt_s, program=p)
    cd = make_controller("cdbs", {"amplitude_ma": 2.5}, **kw)
    assert cd.params()["amplitude_ma"] == p.cdbs_ma.tolist()
    st_ = make_controller("single_threshold", None, **kw).params()
    assert st_["threshold"] == p.single_threshold.tolist() and st_["on_ma"] == p.cdbs_ma.tolist()
    dt = make_controller("dual_threshold", None, **kw).params()
    assert dt["lower"] == p.dual_lower.tolist() and dt["upper"] == p.dual_upper.tolist()
    assert dt["amplitude_min_ma"] == p.lower_ma.tolist()
    assert dt["amplitude_max_ma"] == p.upper_ma.tolist()
    pi = make_controller("pi", None, **kw).params()
    assert pi["setpoint"] == p.pi_setpoint.tolist()
    assert pi["output_max_ma"] == p.upper_ma[:, 0].tolist()
    # cDBS delivers each patient's own amplitude.
    obs, _ = env.reset(seed=2)
    cd.reset(3)
    for _ in range(50):
        obs, _, _, _, info = env.step(cd.act(obs))
    assert np.allclose(info["applied_ma"], p.cdbs_ma, atol=1e-12)
    # Without a program the table's one setting serves every patient.
    plain = make_controller("cdbs", {"amplitude_ma": 2.5}, limits=loop_.limits, dt_s=loop_.dt_s)
    assert plain.params()["amplitude_ma"] == 2.5


def test_the_learner_acts_on_fractions_of_each_window(env):
    wrapped = WindowFractionAction(env)
    assert wrapped.single_action_space.low.tolist() == [0.0]
    assert wrapped.single_action_space.high.tolist() == [1.0]
    top = env.unwrapped.loop.program.upper_ma
    wrapped.reset(seed=3)
    for _ in range(60):
        _, _, _, _, info = wrapped.step(np.full((3, 1), 1.0))
    assert np.array_equal(info["applied_ma"], top)
    assert not np.any(info["shield"]["intervened"])  # a fraction of 1 is the top: no rewrite
    m = wrapped.metadata["action_map"]
    assert m["kind"] == "window_fraction" and m["upper_index"] == 6 + 1 + 1
    assert np.array_equal(window_command(np.full((3, 1), 0.5), [0.0], top), 0.5 * top)


def test_a_learned_controller_maps_its_fraction_with_the_window_it_observes(env):
    import torch

    from neuromod.controllers.learned import LearnedController
    from neuromod.learn.networks import Actor

    wrapped = WindowFractionAction(env)
    torch.manual_seed(0)
    actor = Actor(env.unwrapped.loop.obs_dim, np.zeros(1), np.ones(1), (8,))
    ctrl = LearnedController(actor, action_map=wrapped.metadata["action_map"])
    plain = LearnedController(actor)
    obs, _ = env.reset(seed=4)
    frac = plain.act(obs)
    assert np.all((frac >= 0) & (frac <= 1))
    assert np.array_equal(
        ctrl.act(obs), window_command(frac, [0.0], env.unwrapped.loop.program.upper_ma)
    )


# ---- the shield with programmed windows -------------------------------------------------------
WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0]),
    st.floats(-5, 5),
)


@given(
    tops=st.lists(st.floats(0.0, 3.0), min_size=1, max_size=5),
    data=st.data(),
)
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_no_command_ever_leaves_a_patients_programmed_window(tops, data):
    n = len(tops)
    sh = Shield(LIMITS, 0.02, window_upper_ma=np.array(tops)[:, None])
    prev = np.array([[data.draw(WILD)] for _ in range(n)])
    p = np.array([[data.draw(WILD)] for _ in range(n)])
    u, rec = sh.project(p, prev)
    top = np.array(tops)[:, None]
    assert np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= top + 1e-9)
    ok = np.isfinite(prev)
    step = np.abs(u - np.where(ok, np.minimum(prev, np.inf), u))
    # Ramps hold wherever the window does not override them (a previous above the top).
    inside = ok & (prev <= top) & (prev >= 0)
    assert np.all(step[inside] <= 10.0 * 0.02 + 1e-9)
    if n == 1:  # the one-env path gives the array path's command
        one = Shield(LIMITS, 0.02, window_upper_ma=np.array(tops))
        assert np.array_equal(one.project_values(p[0].tolist(), prev[0].tolist())[0], u[0].tolist())


def test_a_programmed_shield_refuses_bad_windows_and_other_batch_sizes():
    from safety import LimitsError

    with pytest.raises(LimitsError, match="window_upper_ma"):
        Shield(LIMITS, 0.02, window_upper_ma=[[np.nan]])
    lim = StimulationLimits(amplitude_ma=(0.5, 3.0))
    with pytest.raises(LimitsError, match=r"window_upper_ma\[1\]\[0\]"):
        Shield(lim, 0.02, window_upper_ma=[[1.0], [0.2]])
    sh = Shield(LIMITS, 0.02, window_upper_ma=[[1.0], [2.0]])
    with pytest.raises(ValueError, match="2 \\(the programmed envs\\)"):
        sh.project(np.zeros((3, 1)), np.zeros((3, 1)))
    with pytest.raises(AttributeError):
        sh.programmed = None


def test_a_previous_command_above_a_new_window_falls_to_it_at_once_and_says_so():
    sh = Shield(LIMITS, 0.02, window_upper_ma=[[1.0]])
    u, rec = sh.project(np.array([[2.0]]), np.array([[2.5]]))
    assert u[0, 0] == 1.0 and "window_over_ramp_down" in rec.reasons(0)


def test_the_run_table_fits_80_columns(tmp_path):
    from neuromod.cli.run import summary_table

    m = {
        "biomarker_pct_of_off": {"mean": 71.84, "ci95": [60.0, 83.6]},
        "teed_pct_of_cdbs": {"mean": 48.7, "ci95": [32.8, 64.6]},
        "side_effect": {"mean": 0.012, "ci95": [0.0, 0.03]},
        "shield_interventions_pct": {"mean": 0.8, "ci95": [0.7, 0.9]},
        "shield_interventions": {"total": 3},
        "hard_limit_violations": {"total": 0},
        "budget_verdicts": {
            "energy": "fail",
            "side_effect": "uncertain",
            "over_suppression": "pass",
        },
    }
    summary = {
        "scenario": "parkinson_beta",
        "n_patients": 24,
        "reference": "off",
        "controllers": {"single_threshold": m, "ppo_lag": m},
    }
    console = Console(width=80, record=True)
    console.print(summary_table(summary))
    text = console.export_text()
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 80
    for word in ("biomarker", "TEED", "side", "shield", "budgets", "single_threshold"):
        assert word in text


def test_two_channels_under_a_total_current_cap_are_titrated_one_by_one_and_the_session_ends():
    lim = StimulationLimits(
        n_channels=2,
        amplitude_ma=(0.0, 3.0),
        total_current_ma=3.0,
        ramp_up_ma_per_s=10.0,
        ramp_down_ma_per_s=10.0,
    )
    lp = PatientLoop("pavlides", n_patients=2, seed=1, cohort=True, limits=lim, calibration_s=10.0)
    cfg = ProgrammingConfig(**FAST, miss_probability=0.0)
    prog = program_patients(lp, cfg)
    theta = lp.patients.side_effect_threshold_ma
    assert prog.upper_ma.shape == (2, 2)
    assert np.all(prog.upper_ma <= theta[:, None]) and np.all(prog.cdbs_ma <= prog.upper_ma)
    assert {h["channel"] for h in prog.holds[0] if h["phase"] == "ascend"} == {0, 1}
    # Both channels at their upper limits break the 3 mA cap: the hold there takes what the
    # shield allows instead of ramping for ever.
    holds = sum(len(h) for h in prog.holds)
    longest = holds * max(cfg.hold_s, cfg.record_s) + 60.0
    assert np.all(prog.session_s < longest), (prog.session_s, longest)


def test_the_evaluation_audits_each_patients_programmed_top_as_the_windows_top():
    """An applied amplitude above a patient's programmed upper limit breaks ``amplitude_max``
    (and the ramp ceiling, clipped to that top), as one above the stimulator's top does;
    the same amplitude inside the stimulator's window is no violation without a program."""
    from neuromod.runner.audit import _audit_rows
    from neuromod.runner.metrics import Accumulator

    prev = np.array([[1.5], [1.9]])
    applied = np.array([[1.6], [2.0]])  # over its programmed top; at it
    acc = Accumulator(2, 3)
    _audit_rows(LIMITS, 10.0, prev, applied, acc, np.array([[1.5], [2.0]]))
    assert acc.violations.tolist() == [2.0, 0.0]
    assert acc.violation_kinds == {"amplitude_max": 1, "ramp_up": 1}
    plain = Accumulator(2, 3)
    _audit_rows(LIMITS, 10.0, prev, applied, plain)
    assert plain.violations.tolist() == [0.0, 0.0] and plain.violation_kinds == {}
