"""The device runtime (``neuromod.device``): the exported controller commands what the training
stack commands, on every shipped neuromodulation scenario, never leaves the limits whatever
it is fed, runs without torch, gymnasium, cvxpy or scipy, and keeps no memory per period.

"The training stack" is the learned controller (float64, its default) behind the env's
shield, on the run's held-out cohort with the evaluator's seeds (:func:`record_episodes`).
Its commands and the runtime's agree within 1e-9 mA (measured: a few 1e-15 mA, the rounding
of the policy's float64 products in torch and in numpy); the estimate, the detector and the
observation are the simulation's bit for bit (checked in lockstep below).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from neuromod.controllers.learned import LearnedController
from neuromod.device import CONTROLLER_FILE, MANIFEST_FILE, load_controller, load_policy
from neuromod.device.controller import write_controller
from neuromod.device.export import (
    EQUALITY_TOL_MA,
    _shield_wrapper,
    record_episodes,
    replay_recording,
)
from neuromod.envs.neuromod_env import action_map
from neuromod.learn.networks import Actor
from neuromod.runner.build import make_env
from neuromod.scenario import load_scenario
from safety import Shield, StimulationLimits
from safety.audit import count_violations

ROOT = Path(__file__).resolve().parents[1]
OFF_SHIFT = {"epilepsy_rns": 0.0}
"""How far the policy's output is moved down (default 2.0), so each scenario's commands are off
(0 mA) in some periods and sweep the window in others."""
PROGRAMMED_SHIFT = {"quickstart": -3.0, "parkinson_beta": -4.0, "epilepsy_rns": 6.0}
"""The same for the scenarios programmed per patient, whose policies act on fractions of each
window (their observation carries the window): found so that each is off part of the time."""
SCENARIOS = ("quickstart", "parkinson_beta", "kuramoto_dbsgym", "epilepsy_rns")
"""Every shipped neuromodulation scenario (the walkers have no stimulator)."""


def _short(name: str):
    """The shipped scenario with a small cohort, a short calibration and short episodes."""
    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    return s.model_copy(
        update={
            "patients": s.patients.model_copy(update={"held_out": 3}),
            "estimator": s.estimator.model_copy(update={"calibration_s": 20.0}),
            "evaluation": s.evaluation.model_copy(update={"episodes": 2, "episode_s": 3.0}),
            # Short programming holds (where the scenario programs per patient).
            "programming": s.programming.model_copy(
                update={"hold_s": 3.0, "record_s": 4.0, "settle_s": 1.0, "report_delay_s": 1.0}
            ),
        }
    )


def _controller(loop, seed: int = 0, shift: float = 2.0) -> LearnedController:
    """A 64x64 policy moved away from its near-constant start, so the commands sweep the
    window, the shield's ramps bind and stimulation is off (0 mA, the clip squash at the
    window's floor) part of the time, when the detector is not blanked (equality is about
    the pipeline, not skill)."""
    torch.manual_seed(seed)
    lim = loop.limits
    low, high = np.asarray(lim.lower_ma, float), np.asarray(lim.upper_ma, float)
    amap = action_map(loop)
    if amap is not None:
        # A programmed cohort: fractions of each patient's window, up to 1.3 so that some
        # proposals ask for more than the programmed upper limit and the shield projects them.
        low, high = np.zeros(lim.n_channels), np.full(lim.n_channels, 1.3)
    actor = Actor(loop.obs_dim, low, high, (64, 64), "tanh", -0.5, "clip")
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.5 * torch.randn_like(p))
        [*_, last] = [m for m in actor.mean if isinstance(m, torch.nn.Linear)]
        last.bias.sub_(shift)  # below -1 (off) part of the time
    actor.eval()
    rng = np.random.default_rng(seed)
    mean, var = rng.normal(0, 0.3, loop.obs_dim), rng.uniform(0.2, 2.0, loop.obs_dim)
    if amap is not None:  # the window's entries (mA) centred, as a trained normaliser would
        i, c = loop.program_obs_index, lim.n_channels
        mean[i : i + c] = loop.program.lower_ma.mean(axis=0)
        mean[i + c : i + 2 * c] = loop.program.upper_ma.mean(axis=0)
    return LearnedController(actor, mean, var, 10.0, action_map=amap)


@pytest.fixture(scope="module", params=SCENARIOS)
def exported(request, tmp_path_factory):
    """(name, art_dir, recording, replay) for one shortened shipped scenario."""
    name = request.param
    s = _short(name)
    env = make_env(s, "eval")
    try:
        loop = env.unwrapped.loop
        shifts = PROGRAMMED_SHIFT if loop.program is not None else OFF_SHIFT
        ctrl = _controller(loop, shift=shifts.get(name, 2.0))
        w = _shield_wrapper(env)
        art = tmp_path_factory.mktemp(f"device-{name}")
        write_controller(
            art,
            loop,
            ctrl,
            initial_ma=w._initial,
            shield_method=w.shield.method,
            shield_fallback=w.shield.fallback,
            source={"scenario": name},
        )
        rec = record_episodes(env, ctrl, 2)
    finally:
        env.close()
    return name, art, rec, replay_recording(art, rec)


def test_the_runtime_commands_what_the_training_stack_commands(exported):
    name, _, rec, res = exported
    applied = rec["applied"]
    # A test that can fail: the commands move over the window, not a constant.
    assert float(np.ptp(applied)) > 0.5, name
    assert np.all(np.isfinite(res["commands"]))
    assert res["max_abs_diff_ma"] <= EQUALITY_TOL_MA, (name, res["max_abs_diff_ma"])
    assert res["violations"]["total"] == 0, res["violations"]


def test_the_estimate_and_observation_are_the_simulations_bit_for_bit(exported):
    """In lockstep with the recorded commands (``step(..., applied=)``), every observation
    the runtime builds equals the one the training stack's policy saw, bit for bit: the
    level and rhythm filters, the detector (epilepsy_rns) and the observation layout."""
    name, art, rec, _ = exported
    E, T, n, _ = rec["applied"].shape
    for k, pid in enumerate(rec["patient_ids"].tolist()):
        ctrl = load_controller(art, patient=pid)
        for ep in range(E):
            ctrl.reset(rec["z0"][ep, k], rec["lfp0"][ep, k])
            np.testing.assert_array_equal(ctrl.observation, rec["obs"][ep, 0, k], err_msg=name)
            for t in range(1, T):
                ctrl.step(
                    rec["z"][ep, t - 1, k],
                    rec["lfp"][ep, t - 1, k],
                    applied=rec["applied"][ep, t - 1, k],
                )
                np.testing.assert_array_equal(
                    ctrl.observation, rec["obs"][ep, t, k], err_msg=f"{name} ep {ep} t {t}"
                )


def test_the_recorded_episodes_exercise_off_periods_and_the_detector(exported):
    """Stimulation is off in some periods (so the detector is not always blanked), and where
    the scenario has a detector its window is valid in some periods and blanked in others."""
    name, art, rec, _ = exported
    off = np.all(rec["applied"] == 0.0, axis=-1)
    assert 0.02 < float(off.mean()) < 0.98, (name, float(off.mean()))
    m = json.loads((art / MANIFEST_FILE).read_text())
    if m["detector"] is not None:
        valid = rec["obs"][..., m["observation"].index("detector_valid")]
        assert 0 < float(valid.mean()) < 1, name


# ---- the shield, as the runtime calls it -------------------------------------------------
LIMITS = [
    StimulationLimits(),
    StimulationLimits(n_channels=2, amplitude_ma=[(0.0, 3.0), (0.5, 2.0)], total_current_ma=3.5),
    StimulationLimits(n_channels=4, amplitude_ma=(0.0, 2.5), total_current_ma=4.0),
]
values = st.one_of(
    st.floats(-5.0, 8.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e17, 0.0]),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(range(len(LIMITS))), st.data())
def test_project_values_is_project_command_for_command(which, data):
    """:meth:`Shield.project_values` (the runtime's call) gives :meth:`Shield.project`'s
    command, fallback and override for every input, NaN, infinities and 1e308 included."""
    lim = LIMITS[which]
    shield = Shield(lim, 0.02)
    c = lim.n_channels
    p = data.draw(st.lists(values, min_size=c, max_size=c))
    prev = data.draw(st.lists(values, min_size=c, max_size=c))
    u, fb, ov = shield.project_values(p, prev)
    ref, rec = shield.project(np.array([p]), np.array([prev]))
    assert u == ref[0].tolist()
    assert fb == int(rec.fallback[0])
    assert ov == (0 if rec.override is None else int(rec.override[0]))
    ok = count_violations(lim, 0.02, np.array([prev]), np.array([u]))
    assert ok["total"] == 0, ok


# ---- the rhythm filter's specialised step ---------------------------------------------------
samples = st.one_of(
    st.floats(-50.0, 50.0),
    st.sampled_from([math.nan, 400.0, -400.0, 0.0]),
)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(0.8, 0.999),
    st.floats(2.0, 60.0),
    st.floats(1e-3, 10.0),
    st.floats(1e-3, 10.0),
    st.integers(0, 4),
    st.lists(st.lists(samples, min_size=1, max_size=12), min_size=1, max_size=30),
)
def test_the_oscillator_step_is_the_general_step_bit_for_bit(a, f0, q, r, max_rej, blocks):
    """``filter2_oscillator`` (the runtime's rhythm step) leaves the state, the rejection
    and the missing counts exactly where ``filter2`` does: gated samples, forced
    re-acquisitions (few rejections allowed in a row), dropouts."""
    from neuromod.device.kalman import filter2, filter2_oscillator, is_oscillator
    from neuromod.estimation import OscillatorModel

    osc = OscillatorModel(np.array([f0]), 500.0, np.array([a]), np.array([q]), np.array([r]))
    F, H, Q, R = osc.state_space()
    const = [*F[0].ravel().tolist(), *Q[0].ravel().tolist(), *H[0].tolist(), float(R[0])]
    assert is_oscillator(const)
    v0 = q / max(1 - a * a, 1e-6)
    s1, s2 = [0.0, 0.0, v0, 0.0, 0.0, v0, 0], [0.0, 0.0, v0, 0.0, 0.0, v0, 0]
    gate = 15.136705226623606
    for zs in blocks:
        rej1, miss1, _ = filter2(s1, const, zs, None, gate, max_rej)
        rej2, miss2 = filter2_oscillator(s2, const, zs, gate, max_rej)
        assert s1 == s2 and rej1 == rej2 and miss1 == miss2


# ---- whatever the inputs, the command stays inside the limits ------------------------------
@pytest.fixture(scope="module")
def quickstart_art(tmp_path_factory):
    s = _short("quickstart")
    env = make_env(s, "eval")
    try:
        loop = env.unwrapped.loop
        w = _shield_wrapper(env)
        art = tmp_path_factory.mktemp("device-fuzz")
        write_controller(
            art,
            loop,
            _controller(loop, seed=3),
            initial_ma=w._initial,
            shield_method=w.shield.method,
            shield_fallback=w.shield.fallback,
            source={},
        )
        rec = record_episodes(env, _controller(loop, seed=3), 1)
    finally:
        env.close()
    return art, rec


garbage = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0]),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_the_runtime_never_commands_outside_the_limits(quickstart_art, data):
    """Biomarker and LFP values of any float (NaN, infinities, 1e308: dropouts, saturated
    amplifiers, a broken lead), and delivered-amplitude reports that are NaN or out of the
    window: every command is finite and passes the independent audit."""
    art, _ = quickstart_art
    ctrl = load_controller(art)
    spp = ctrl.samples_per_period
    prev = np.asarray(ctrl.limits.safe_default, float)
    cmd = ctrl.reset(data.draw(garbage), data.draw(st.lists(garbage, min_size=spp, max_size=spp)))
    # The patient's programmed top where the export is programmed (the shipped quickstart).
    top = None if ctrl.program is None else np.asarray(ctrl.program[1], float)
    for _ in range(data.draw(st.integers(5, 40))):
        assert np.all(np.isfinite(cmd))
        audit = count_violations(ctrl.limits, ctrl.dt_s, prev[None], cmd[None], top)
        assert audit["total"] == 0, audit
        prev = cmd.copy()
        report = None
        if data.draw(st.booleans()):
            report = [data.draw(garbage) for _ in range(ctrl.n_channels)]
            prev = np.asarray(report, float)
        z = data.draw(garbage)
        lfp = data.draw(st.lists(garbage, min_size=spp, max_size=spp))
        cmd = ctrl.step(z, lfp, applied=report)
    audit = count_violations(ctrl.limits, ctrl.dt_s, prev[None], cmd[None], top)
    assert audit["total"] == 0, audit


# ---- the artifact: numpy only, checked, fixed memory --------------------------------------
BLOCKED = ("torch", "gymnasium", "cvxpy", "scipy", "filterpy", "osqp", "sklearn")


def test_the_runtime_loads_and_runs_without_torch_gymnasium_cvxpy_or_scipy(
    quickstart_art, tmp_path
):
    art, rec = quickstart_art
    inputs = tmp_path / "inputs.npz"
    np.savez(
        inputs,
        z0=rec["z0"][0, 0],
        lfp0=rec["lfp0"][0, 0],
        z=rec["z"][0, :, 0],
        lfp=rec["lfp"][0, :, 0],
    )
    code = textwrap.dedent(
        f"""
        import importlib.abc, json, sys
        BLOCKED = {BLOCKED!r}
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
                return None
        sys.meta_path.insert(0, Block())
        import numpy as np
        from neuromod.device import load_controller
        d = np.load({str(inputs)!r})
        ctrl = load_controller({str(art)!r})
        out = [ctrl.reset(float(d["z0"]), d["lfp0"]).tolist()]
        for t in range(len(d["z"]) - 1):
            out.append(ctrl.step(float(d["z"][t]), d["lfp"][t]).tolist())
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        print(json.dumps({{"commands": out, "heavy": heavy}}))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["heavy"] == []
    cmds = np.array(got["commands"])
    T = cmds.shape[0]
    assert np.max(np.abs(cmds - rec["applied"][0, :T, 0])) <= EQUALITY_TOL_MA


def test_a_period_keeps_no_memory_and_its_peak_does_not_grow(quickstart_art):
    """tracemalloc over the whole period (estimate, detect, observe, act, shield): after
    warm-up nothing is retained, and the transient peak of 2000 periods is that of 200."""
    art, rec = quickstart_art
    ctrl = load_controller(art)
    z, lfp = rec["z"][0, :, 0].tolist(), list(rec["lfp"][0, :, 0])
    T = len(z)
    ctrl.reset(rec["z0"][0, 0], rec["lfp0"][0, 0])
    for t in range(50):
        ctrl.step(z[t % T], lfp[t % T])

    def measure(n: int) -> tuple[int, int]:
        tracemalloc.start()
        try:
            base, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            for t in range(n):
                ctrl.step(z[t % T], lfp[t % T])
            cur, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return cur - base, peak - base

    measure(200)  # tracemalloc's own first-use allocations
    kept_200, peak_200 = measure(200)
    kept_2000, peak_2000 = measure(2000)
    assert kept_200 <= 256 and kept_2000 <= 256, (kept_200, kept_2000)
    assert peak_2000 <= peak_200 + 256, (peak_200, peak_2000)
    assert peak_2000 <= 16_384, peak_2000


def test_a_damaged_or_foreign_export_is_refused_in_one_line(quickstart_art, tmp_path):
    import shutil

    art, _ = quickstart_art
    bad = tmp_path / "bad"
    shutil.copytree(art, bad)
    data = bytearray((bad / CONTROLLER_FILE).read_bytes())
    data[-40] ^= 0xFF
    (bad / CONTROLLER_FILE).write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checksum mismatch"):
        load_controller(bad)
    with pytest.raises(ValueError, match="not in this export"):
        load_controller(art, patient=99)
    m = json.loads((art / MANIFEST_FILE).read_text())
    m["format_version"] = 99
    shutil.copytree(art, tmp_path / "v99")
    (tmp_path / "v99" / MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(ValueError, match="format version 99"):
        load_controller(tmp_path / "v99")
    # An edited limit is refused like a damaged file (the settings' checksum).
    m = json.loads((art / MANIFEST_FILE).read_text())
    m["limits"]["amplitude_ma"] = [0.0, 3.5]
    shutil.copytree(art, tmp_path / "edited")
    (tmp_path / "edited" / MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(ValueError, match="settings checksum mismatch"):
        load_controller(tmp_path / "edited")
    # The policy alone loads from a controller export too.
    assert load_policy(art).obs_dim == load_controller(art).obs_dim
