"""Device-runtime latency: the exported controller's period against the training stack's, on
the same recorded inputs, for every shipped neuromodulation scenario.

    python benchmarks/device.py            # --save appends it to benchmarks/results/device.json

Per scenario: one held-out patient of the scenario's evaluation cohort (its calibration), a
64x64 tanh policy behind its normaliser (``LearnedController``, float64, its default), the
artifact written by :func:`neuromod.device.controller.write_controller` and one recorded
evaluation episode of ``--steps`` periods (the training stack closed loop: measured
biomarker, sensed LFP, the commands the patient received). Then, on that recording, the
two chains, each period with the recorded command as what was applied:

- the **training stack**: ``Estimator.update``, the seizure detector where the scenario has
  one (``PatientLoop._detect``), ``PatientLoop.observation``, ``LearnedController.act``
  (torch, no grad, one thread) and ``safety.Shield.project`` from the applied command;
- the **runtime**: ``DeviceController.step(z, lfp)``, the same five stages (numpy and the
  standard library), closed loop on the recorded inputs: its commands are the recorded ones
  (to rounding, the replay's figure below), so both chains see the same applied amplitudes.

Each period is timed with ``time.perf_counter_ns``; the two chains alternate in blocks of
500 periods (so both see the same machine), after 500 periods of warm-up each. Beside them,
the p99/p50 of a fixed piece of numpy and torch work (``benchmarks/loop.py``'s), for the tail
this machine makes by itself, and the largest difference between the runtime's commands
replayed closed loop and the training stack's. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402
from benchmarks.loop import machine_jitter  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("quickstart", "parkinson_beta", "kuramoto_dbsgym", "epilepsy_rns")
BLOCK = 500
EPISODE_S = 600.0
"""The recorded episode's length cap (the recording stops after the periods timed)."""


def _scenario(name: str, calibration_s: float):
    from neuromod.scenario import load_scenario

    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    return s.model_copy(
        update={
            "patients": s.patients.model_copy(update={"held_out": 1}),
            "estimator": s.estimator.model_copy(update={"calibration_s": calibration_s}),
            "evaluation": s.evaluation.model_copy(update={"episodes": 1, "episode_s": EPISODE_S}),
        }
    )


def _policy(loop, seed: int):
    import torch

    from neuromod.controllers.learned import LearnedController
    from neuromod.envs.neuromod_env import action_map
    from neuromod.learn.networks import Actor

    torch.manual_seed(seed)
    lim = loop.limits
    amap = action_map(loop)  # a programmed patient: the policy acts on fractions of the window
    low, high = (
        (lim.lower_ma, lim.upper_ma)
        if amap is None
        else (np.zeros(lim.n_channels), np.ones(lim.n_channels))
    )
    actor = Actor(loop.obs_dim, low, high, (64, 64), "tanh")
    with torch.no_grad():  # commands that move (the initial policy is near-constant)
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    actor.eval()
    return LearnedController(
        actor, np.zeros(loop.obs_dim), np.ones(loop.obs_dim), 10.0, action_map=amap
    )


def _stack_period(loop, ctrl, shield, z, lfp, applied) -> None:
    """The training stack's period on recorded inputs (``PatientLoop.step`` without the
    patient simulation and scoring), open loop: ``applied`` is what the patient received."""
    u = applied[None, :]
    loop.applied = u
    loop.estimate = loop.estimator.update(z, lfp[None, :], u)
    if loop.detector is not None:
        loop.patients.lfp = lfp[None, :]
        loop._detect(u)
    cmd = ctrl.act(loop.observation())
    shield.project(np.asarray(cmd, float).reshape(1, -1), u)


def one(name: str, steps: int, seed: int, calibration_s: float) -> dict:
    import torch

    from neuromod.device import load_controller
    from neuromod.device.controller import write_controller
    from neuromod.device.export import _shield_wrapper, record_episodes, replay_recording
    from neuromod.runner.build import make_env

    torch.set_num_threads(1)
    s = _scenario(name, calibration_s)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        env = make_env(s, "eval")
    loop = env.unwrapped.loop
    ctrl = _policy(loop, seed)
    w = _shield_wrapper(env)
    with tempfile.TemporaryDirectory() as d:
        write_controller(
            d,
            loop,
            ctrl,
            initial_ma=w._initial,
            shield_method=w.shield.method,
            shield_fallback=w.shield.fallback,
            source={"benchmark": "device", "scenario": name},
        )
        n = steps + BLOCK
        rec = record_episodes(env, ctrl, 1, n)
        replay = replay_recording(d, rec)
        rt = load_controller(d)
    z, lfp, applied = rec["z"][0, :, 0], rec["lfp"][0, :, 0], rec["applied"][0, :, 0]
    shield = w.shield
    clock = time.perf_counter_ns
    t_stack, t_rt = [], []
    loop.estimator.reset()
    if loop.detector is not None:
        loop.detector.reset()
    rt.reset(rec["z0"][0, 0], rec["lfp0"][0, 0])
    zl, lfpl = z.tolist(), list(lfp)
    for start in range(0, n, BLOCK):
        for t in range(start, min(start + BLOCK, n)):
            t0 = clock()
            _stack_period(loop, ctrl, shield, z[t : t + 1], lfp[t], applied[t])
            t_stack.append(clock() - t0)
        for t in range(start, min(start + BLOCK, n)):
            t0 = clock()
            rt.step(zl[t], lfpl[t])  # closed loop: its commands are the recorded ones
            t_rt.append(clock() - t0)
    env.close()
    a, b = np.array(t_stack[BLOCK:]) / 1e3, np.array(t_rt[BLOCK:]) / 1e3
    sp50, sp99 = float(np.percentile(a, 50)), float(np.percentile(a, 99))
    rp50, rp99 = float(np.percentile(b, 50)), float(np.percentile(b, 99))
    return {
        "stack_p50_us": round(sp50, 1),
        "stack_p99_us": round(sp99, 1),
        "runtime_p50_us": round(rp50, 1),
        "runtime_p99_us": round(rp99, 1),
        "speedup_p50": round(sp50 / rp50, 2),
        "speedup_p99": round(sp99 / rp99, 2),
        "runtime_p99_over_p50": round(rp99 / rp50, 2),
        "max_abs_diff_ma": replay["max_abs_diff_ma"],
        "hard_limit_violations": replay["violations"]["total"],
        "obs_dim": int(loop.obs_dim),
        "lfp_samples_per_period": int(loop.patients.samples_per_period),
        "detector": loop.detector is not None,
        "periods_timed": len(b),
    }


def run(steps: int, seed: int, calibration_s: float, scenarios: tuple[str, ...]) -> dict:
    out = {name: one(name, steps, seed, calibration_s) for name in scenarios}
    ratios = [v["speedup_p50"] for v in out.values()]
    return {
        "scenarios": out,
        "min_speedup_p50": min(ratios),
        "max_runtime_p99_over_p50": max(v["runtime_p99_over_p50"] for v in out.values()),
        "max_abs_diff_ma": max(v["max_abs_diff_ma"] for v in out.values()),
        "fixed_work_jitter": machine_jitter(),
        "policy": "Actor 64x64 tanh + normaliser; stack: LearnedController float64, torch 1 thread",
        "steps": steps,
        "machine": machine(),
        "date": today(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000, help="periods timed per scenario")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration-s", type=float, default=20.0)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument(
        "--save", action="store_true", help="append the result to benchmarks/results/device.json"
    )
    args = ap.parse_args()
    names = tuple(x for x in args.scenarios.split(",") if x)
    res = run(args.steps, args.seed, args.calibration_s, names)
    if args.save:
        path = Path(__file__).parent / "results" / "device.json"
        saved = json.loads(path.read_text()) if path.exists() else {"runs": []}
        saved["runs"].append(res)
        path.write_text(json.dumps(saved, indent=1) + "\n")
    for name, v in res["scenarios"].items():
        print(
            f"{name}: stack p50 {v['stack_p50_us']} / p99 {v['stack_p99_us']} us, runtime "
            f"p50 {v['runtime_p50_us']} / p99 {v['runtime_p99_us']} us: {v['speedup_p50']}x "
            f"at p50; max |diff| {v['max_abs_diff_ma']:.2g} mA"
        )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
