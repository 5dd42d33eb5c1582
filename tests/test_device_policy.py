"""The exported policy (``neuromod.device``): numpy acts as the learned controller does, loads
without torch, refuses a damaged file, and allocates nothing per period once warm.

How close "as the controller does" is: the normaliser and the box map are the controller's
bit for bit (float64 and float32 operations in the same order); the float32 matrix products
and exp/tanh are numpy's (OpenBLAS, numpy's SIMD loops) where the controller's are torch's
(MKL, SLEEF), which may round differently in the last float32 place. The amplitudes then agree
to float32 rounding, not to 1e-9 mA: torch itself gives amplitudes that differ by as much
between a batch and the same observations one row at a time (checked below), so a tolerance
tighter than float32's cannot hold against torch on any runtime that is not torch's own.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from neuromod.controllers.learned import LearnedController
from neuromod.device import FORMAT_VERSION, NumpyPolicy, export_policy, load_policy
from neuromod.device.artifact import MANIFEST_FILE, POLICY_FILE
from neuromod.learn.networks import Actor
from neuromod.learn.td3_lag import DeterministicActor

ROOT = Path(__file__).resolve().parents[1]
OBS_DIM = 6
LOW, HIGH = np.array([0.0, -1.0, 0.5]), np.array([3.0, 2.0, 5.0])
F32_TOL_MA = 64 * float(np.finfo(np.float32).eps) * float(np.max(np.abs(HIGH - LOW)))
"""64 float32 ulps of the widest channel (~4e-5 mA): the agreement float32 arithmetic in
another library's order can promise for these small MLPs (measured: a few 1e-7 mA)."""

KINDS = {
    "gaussian-tanh": lambda: Actor(OBS_DIM, LOW, HIGH, (16, 16), "tanh", -0.5, "tanh"),
    "gaussian-clip": lambda: Actor(OBS_DIM, LOW, HIGH, (16, 16), "tanh", -0.5, "clip"),
    "gaussian-relu": lambda: Actor(OBS_DIM, LOW, HIGH, (16, 16), "relu", -0.5, "tanh"),
    "deterministic-relu": lambda: DeterministicActor(OBS_DIM, LOW, HIGH, (16, 16), "relu"),
    "deterministic-tanh": lambda: DeterministicActor(OBS_DIM, LOW, HIGH, (16, 16), "tanh"),
}


F64_TOL_MA = 1e-9
"""What the device runtime promises in float64: the controller's amplitudes within 1e-9 mA
(measured: about 1e-15)."""


def _controller(
    kind: str, *, normalizer: bool = True, precision: str = "float32"
) -> LearnedController:
    torch.manual_seed(0)
    actor = KINDS[kind]()
    with torch.no_grad():  # away from the initial near-centre policy: amplitudes spread out
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    actor.eval()
    rng = np.random.default_rng(1)
    if not normalizer:
        return LearnedController(actor, precision=precision)
    mean, var = rng.normal(0, 1, OBS_DIM), rng.uniform(0.1, 4, OBS_DIM)
    return LearnedController(actor, mean, var, 5.0, precision=precision)


def _observations(n: int = 4000, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 4.0, (n, OBS_DIM))
    k = n // 20  # 5 % each: all past the normaliser's clip, one feature past it, large, inf
    obs[:k] = rng.choice([-1e6, 1e6], (k, OBS_DIM))
    obs[k : 2 * k, 0] = 1e6
    obs[2 * k : 3 * k] *= 1e3
    obs[3 * k : 3 * k + min(k, 10)] = np.inf * rng.choice([-1.0, 1.0], (min(k, 10), OBS_DIM))
    return obs


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every kind, with and without a normaliser, in float32 and float64, exported once:
    (controller, folder) by (kind, normaliser, precision)."""
    out = {}
    for kind in KINDS:
        for norm in (True, False):
            for prec in ("float32", "float64"):
                ctrl = _controller(kind, normalizer=norm, precision=prec)
                d = tmp_path_factory.mktemp(f"{kind}-{norm}-{prec}")
                export_policy(ctrl, d, source={"kind": kind, "normalizer": norm})
                out[kind, norm, prec] = ctrl, d
    return out


@pytest.mark.parametrize("prec", ["float32", "float64"])
@pytest.mark.parametrize("norm", [True, False], ids=["normalizer", "raw"])
@pytest.mark.parametrize("kind", list(KINDS))
def test_the_numpy_policy_acts_as_the_learned_controller(exported, kind, norm, prec):
    ctrl, d = exported[kind, norm, prec]
    policy = load_policy(d)
    assert policy.precision == ctrl.precision == prec
    tol = F32_TOL_MA if prec == "float32" else F64_TOL_MA
    obs = _observations()
    if not norm:  # raw infinities reach the MLP (inf - inf = NaN in both): finite rows only
        obs = obs[np.isfinite(obs).all(axis=1)]
    ref, got = ctrl.act(obs), policy.act(obs)
    assert got.dtype == np.float64 and got.shape == ref.shape == (obs.shape[0], 3)
    diff = np.abs(got - ref).max()
    assert diff <= tol, diff
    print(f"{kind} {norm} {prec}: max |diff| {diff:.3g} mA, {np.mean(got == ref):.1%} identical")
    assert np.all((got >= LOW - 1e-6) & (got <= HIGH + 1e-6))
    # One observation at a time (what a device asks each period), as the controller does.
    for i in (0, 150, 250, 500, 605, 1000, 2000, -1):
        one = policy.act(obs[i])
        assert one.shape == (3,)
        assert np.abs(one - ctrl.act(obs[i])).max() <= tol
        # (numpy's one-row product is BLAS's gemv, not the batch's gemm: equal to rounding)
        assert np.abs(one - got[i]).max() <= tol


@pytest.mark.parametrize("norm", [True, False], ids=["normalizer", "raw"])
@pytest.mark.parametrize("kind", list(KINDS))
def test_the_runtimes_one_row_path_acts_as_the_learned_controller(exported, kind, norm):
    """``act_row`` (the device runtime's call: biases folded into the products) gives the
    controller's float64 amplitudes within 1e-9 mA, row by row, and allocates nothing."""
    ctrl, d = exported[kind, norm, "float64"]
    policy = load_policy(d)
    obs = _observations(1000)
    obs = obs[np.isfinite(obs).all(axis=1)]  # the runtime's observations are bounded
    ref = ctrl.act(obs)
    out = np.empty(3)
    worst = max(
        float(np.abs(policy.act_row(o, out) - r).max()) for o, r in zip(obs, ref, strict=True)
    )
    assert worst <= F64_TOL_MA, worst
    rows = list(obs[:500])
    policy.act_row(rows[0], out)
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for o in rows:
            policy.act_row(o, out)
        cur, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert cur - base <= 64 and peak - base <= 1024, (cur - base, peak - base)
    with pytest.raises(ValueError, match="float64"):
        load_policy(exported[kind, norm, "float32"][1]).act_row(obs[0], out)


def test_torch_itself_agrees_only_to_float32_rounding_between_batch_and_row(exported):
    # Why the tolerance is float32's: the reference is not stable below it either.
    ctrl, _ = exported["deterministic-relu", True, "float32"]
    obs = _observations(300)
    rows = np.stack([ctrl.act(o) for o in obs])
    assert np.abs(rows - ctrl.act(obs)).max() <= F32_TOL_MA


@pytest.mark.parametrize("kind", ["gaussian-tanh", "gaussian-clip", "deterministic-relu"])
def test_the_normaliser_and_the_box_map_are_the_controllers_bit_for_bit(exported, kind):
    ctrl, d = exported[kind, True, "float32"]
    policy = load_policy(d)
    obs = _observations()
    b = policy._buffers(obs.shape[0])
    out = np.empty((obs.shape[0], 3))
    policy.act_into(obs, out)
    assert np.array_equal(b["x"], ctrl.normalize(obs).astype(np.float32))
    # The squashed pre-box output ``f`` left in the last hidden buffer: the controller's box
    # map on it gives the policy's amplitudes exactly.
    f = b["h"][-1]
    assert np.array_equal(out, (ctrl._low + (f + 1.0) * 0.5 * ctrl._range).astype(np.float64))


def test_nan_propagates_as_in_the_controller(exported):
    # LearnedController has no NaN check: NaN observations give NaN amplitudes (the env's
    # shield is what stands behind it); the numpy policy does the same, row by row.
    for norm, prec in ((True, "float32"), (False, "float32"), (True, "float64")):
        ctrl, d = exported["gaussian-tanh", norm, prec]
        obs = np.random.default_rng(4).normal(0.0, 4.0, (64, OBS_DIM))
        obs[3, 2] = np.nan
        obs[5] = np.nan
        ref, got = ctrl.act(obs), load_policy(d).act(obs)
        assert np.array_equal(np.isnan(got), np.isnan(ref))
        assert np.isnan(got[[3, 5]]).all() and not np.isnan(np.delete(got, [3, 5], 0)).any()


def test_the_artifact_holds_plain_arrays_and_a_manifest(exported):
    ctrl, d = exported["gaussian-tanh", True, "float32"]
    manifest = json.loads((d / MANIFEST_FILE).read_text())
    assert manifest["format_version"] == FORMAT_VERSION
    assert manifest["source"] == {"kind": "gaussian-tanh", "normalizer": True}
    assert manifest["numpy_version"] == np.__version__ and manifest["neuromod_version"]
    assert manifest["steps"] == ["linear", "sigmoid_tanh", "linear", "sigmoid_tanh", "linear"]
    assert manifest["obs_dim"] == OBS_DIM and manifest["n_channels"] == 3
    with np.load(d / POLICY_FILE, allow_pickle=False) as z:
        assert sorted(z.files) == sorted(manifest["arrays"])
        for name in z.files:
            meta = manifest["arrays"][name]
            assert list(z[name].shape) == meta["shape"] and z[name].dtype.str == meta["dtype"]
        assert z["w0"].dtype == np.float32 and z["w0"].shape == (OBS_DIM, 16)
        assert np.array_equal(z["w0"], ctrl.actor.mean[0].weight.detach().numpy().T)
        assert np.array_equal(z["b2"], ctrl.actor.mean[4].bias.detach().numpy())
        assert z["obs_mean"].dtype == np.float64 and np.array_equal(z["obs_var"], ctrl.obs_var)
        assert z["low"].dtype == np.float32 and str(z["squash"]) == "tanh"
    _, raw = exported["deterministic-relu", False, "float32"]
    with np.load(raw / POLICY_FILE, allow_pickle=False) as z:
        assert "obs_mean" not in z.files and json.loads((raw / MANIFEST_FILE).read_text())[
            "steps"
        ] == ["linear", "relu", "linear", "relu", "linear"]


def test_a_damaged_policy_or_an_unknown_version_is_refused(exported, tmp_path):
    _, d = exported["deterministic-relu", True, "float32"]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / MANIFEST_FILE).write_bytes((d / MANIFEST_FILE).read_bytes())
    data = bytearray((d / POLICY_FILE).read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, inside an array
    (bad / POLICY_FILE).write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checksum mismatch") as e:
        load_policy(bad)
    assert "\n" not in str(e.value) and POLICY_FILE in str(e.value)
    manifest = json.loads((d / MANIFEST_FILE).read_text())
    (bad / POLICY_FILE).write_bytes((d / POLICY_FILE).read_bytes())
    (bad / MANIFEST_FILE).write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(ValueError, match="format version 99 is unknown") as e:
        load_policy(bad)
    assert "\n" not in str(e.value)
    (bad / MANIFEST_FILE).write_text(json.dumps(manifest))
    assert isinstance(load_policy(bad), NumpyPolicy)  # the intact pair loads again


def test_loading_and_acting_need_numpy_only(exported, tmp_path):
    ctrl, d = exported["gaussian-clip", True, "float64"]
    obs = _observations(50)
    np.save(tmp_path / "obs.npy", obs)
    np.save(tmp_path / "ref.npy", ctrl.act(obs))
    script = textwrap.dedent(
        f"""
        import sys
        for name in ("torch", "gymnasium", "cvxpy", "scipy"):
            sys.modules[name] = None  # any import of them fails
        import numpy as np
        from neuromod.device import load_policy
        policy = load_policy({str(d)!r})
        obs = np.load({str(tmp_path / "obs.npy")!r})
        ref = np.load({str(tmp_path / "ref.npy")!r})
        assert np.abs(policy.act(obs) - ref).max() <= {F64_TOL_MA!r}
        heavy = sorted(m for m in ("torch", "gymnasium", "cvxpy", "scipy", "neuromod.learn",
                                   "neuromod.controllers") if sys.modules.get(m) is not None)
        assert not heavy, heavy
        print("ok")
        """
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120
    )
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


@pytest.mark.parametrize("prec", ["float32", "float64"])
@pytest.mark.parametrize("n", [1, 16])
def test_act_into_allocates_nothing_once_warm(exported, n, prec):
    _, d = exported["gaussian-tanh", True, prec]
    policy = load_policy(d)
    obs = _observations(n, seed=5)
    out = np.empty((n, 3))
    policy.act_into(obs, out)  # warm-up: the buffers for this n
    first = out.copy()
    act_into = policy.act_into
    tracemalloc.start()
    try:
        act_into(obs, out)
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(1000):
            act_into(obs, out)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    retained, transient = current - before, peak - before
    # Nothing kept per call, and no array data made per call: what a call allocates at all
    # is numpy's per-ufunc bookkeeping (a few hundred bytes, freed before it returns), the
    # same for one row as for sixteen.
    print(f"n={n}: retained {retained} B, transient peak {transient} B over 1000 calls")
    assert retained < 1024, retained
    assert transient < 2048, transient
    assert np.array_equal(out, first)


def test_a_trained_run_exports_from_its_checkpoint(tmp_path):
    import gymnasium as gym

    import neuromod.envs  # noqa: F401  (registers the ids)
    from neuromod.controllers import load_learned
    from neuromod.learn import PPOLagConfig, TD3LagConfig, train

    def cohort():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return gym.make_vec(
                "neuromod/LinearBiomarker-v0", num_envs=4, calibration_s=8.0, episode_s=1.0
            )

    configs = {
        "ppo": PPOLagConfig(
            total_env_steps=4 * 16 * 2,
            num_envs=4,
            rollout_steps=16,
            update_epochs=1,
            num_minibatches=2,
            hidden_sizes=(16, 16),
            budgets={"energy": 0.1},
        ),
        "td3": TD3LagConfig(
            total_env_steps=4 * 10 * 3,
            num_envs=4,
            epoch_steps=10,
            learning_starts=20,
            batch_size=16,
            hidden_sizes=(16, 16),
            budgets={"energy": 0.1},
            normalize_obs=True,
        ),
    }
    for name, cfg in configs.items():
        run = tmp_path / name
        train(cfg, cohort, out_dir=run)
        ctrl = load_learned(run)
        art = export_policy(ctrl, tmp_path / f"{name}-export", source={"run": str(run)})
        policy = load_policy(art)
        obs, _ = cohort().reset(seed=3)
        rng = np.random.default_rng(6)
        extreme = rng.choice([-1e6, 1e6], (50, obs.shape[1]))
        obs = np.concatenate([obs, rng.normal(0.0, 10.0, (500, obs.shape[1])), extreme])
        diff = np.abs(policy.act(obs) - ctrl.act(obs)).max()
        print(f"{name} checkpoint: max |diff| {diff:.3g} mA")
        assert ctrl.precision == policy.precision == "float64"  # the defaults: as evaluated
        assert diff <= F64_TOL_MA
        assert policy.obs_mean is not None  # both runs normalise their observations
