"""Control-loop latency: one patient's full device step, against the same chain with cvxpy.

    python benchmarks/loop.py --json          # --save appends it to benchmarks/results/loop.json

One device step, as a stimulator would run it every control period (20 ms): the estimator's
update for the period (``neuromod.estimation.Estimator.update``: the biomarker-level Kalman
filter and the rhythm filter over the period's 10 LFP samples), the observation built from
the estimate (``PatientLoop.observation``), the policy (a 64x64 tanh
``neuromod.learn.networks.Actor`` behind its observation normaliser, i.e.
``LearnedController.act``: torch, no grad, one thread) and the shield
(``safety.Shield.project`` with the patient's limits and the previous command).

The measurements come from a Pavlides patient recorded beforehand (biomarker, LFP, under a
titration-like probe), so the patient simulation is not in the timing. 10^4 steps are timed
after 500 of warm-up, each stage with ``time.perf_counter_ns``. Beside it, the same chain
with the shield solved by cvxpy each step (``Shield(limits, dt, method="cvxpy")``), and the
chain with the estimator forced onto its general stacked-matrix path (the code before the
two-state path of ``BatchKalman.run``), for the before/after of that change, and the p99/p50
of a fixed piece of numpy and torch work, for how much of a tail this machine and runtime make
by themselves. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402


def record(n_steps: int, seed: int, calibration_s: float) -> tuple:
    """A calibrated one-patient Pavlides loop and its recorded (z, lfp, applied) per step."""
    from neuromod.loop import PatientLoop, probe_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        loop = PatientLoop("pavlides", n_patients=1, seed=seed, calibration_s=calibration_s)
    m = loop.patients
    u = probe_sequence(np.random.default_rng(seed), n_steps, loop.dt_s, loop.limits)
    m.reset(seed=seed)
    z = np.empty((n_steps, 1))
    lfp = np.empty((n_steps, 1, m.samples_per_period))
    for t in range(n_steps):
        z[t] = m.step(u[t][None, :])[:, 0]
        lfp[t] = m.lfp
    return loop, z, lfp, u[:, None, :]


def chain(loop, z, lfp, u_rec, shield, ctrl, warmup: int) -> dict[str, np.ndarray]:
    """Time every stage of the device step over the recording; per-step ns arrays."""
    from neuromod.estimation import Estimator

    loop.estimator = Estimator(
        loop.arx, loop.oscillator, initial_level=loop.level_off, initial_var=loop.level_off_var
    )
    est = loop.estimator
    n = len(z)
    t_est, t_pol, t_sh, t_step = (np.empty(n, np.int64) for _ in range(4))
    prev = np.zeros((1, loop.limits.n_channels))
    clock = time.perf_counter_ns
    for t in range(n):
        t0 = clock()
        loop.estimate = est.update(z[t], lfp[t], u_rec[t])
        t1 = clock()
        loop.applied = prev
        u = ctrl.act(loop.observation())
        t2 = clock()
        prev, _ = shield.project(u, prev)
        t3 = clock()
        t_est[t], t_pol[t], t_sh[t], t_step[t] = t1 - t0, t2 - t1, t3 - t2, t3 - t0
    keep = slice(warmup, None)
    return {
        "step": t_step[keep],
        "estimator": t_est[keep],
        "policy": t_pol[keep],
        "shield": t_sh[keep],
    }


def machine_jitter(n: int = 10_000) -> dict[str, float]:
    """p50 and p99 of a fixed piece of work of the same kind as the device step (40 small
    numpy operations and three 64x64 torch products, about 50 us): how much of a tail this
    machine and runtime make by themselves, measured in the same run."""
    import torch

    a, v = np.full((2, 2), 0.5), np.linspace(0.0, 1.0, 8)
    w, x, b = torch.full((64, 64), 0.01), torch.ones(1, 64), torch.zeros(64)
    t = np.empty(n, np.int64)
    clock = time.perf_counter_ns
    for i in range(n + 500):
        t0 = clock()
        for _ in range(20):
            np.dot(a, a)
            np.clip(v, 0.1, 0.9)
        for _ in range(3):
            torch.addmm(b, x, w)
        if i >= 500:
            t[i - 500] = clock() - t0
    p50, p99 = _us(t, 50), _us(t, 99)
    return {"p50_us": p50, "p99_us": p99, "p99_over_p50": round(p99 / p50, 2)}


def _us(x: np.ndarray, q: float) -> float:
    return round(float(np.percentile(x, q)) / 1e3, 1)


def run(steps: int, warmup: int, seed: int, calibration_s: float) -> dict:
    import torch

    from neuromod.controllers.learned import LearnedController
    from neuromod.estimation import BatchKalman
    from neuromod.learn.networks import Actor
    from safety import Shield

    torch.set_num_threads(1)
    n = warmup + steps
    loop, z, lfp, u_rec = record(n, seed, calibration_s)
    torch.manual_seed(seed)
    actor = Actor(loop.obs_dim, loop.limits.lower_ma, loop.limits.upper_ma, (64, 64), "tanh")
    actor.eval()
    obs_mean, obs_var = np.zeros(loop.obs_dim), np.ones(loop.obs_dim)
    ctrl = LearnedController(actor, obs_mean, obs_var)
    fast = Shield(loop.limits, loop.dt_s)
    ref = Shield(loop.limits, loop.dt_s, method="cvxpy")

    ours = chain(loop, z, lfp, u_rec, fast, ctrl, warmup)
    naive = chain(loop, z, lfp, u_rec, ref, ctrl, warmup)
    saved = BatchKalman.SCALAR_MAX_N
    BatchKalman.SCALAR_MAX_N = 0  # every filter on the general (stacked 2x2 products) path
    try:
        general = chain(loop, z, lfp, u_rec, fast, ctrl, warmup)
    finally:
        BatchKalman.SCALAR_MAX_N = saved
    p50, naive50 = _us(ours["step"], 50), _us(naive["step"], 50)
    return {
        "step_p50_us": p50,
        "step_p99_us": _us(ours["step"], 99),
        "naive_step_p50_us": naive50,
        "naive_step_p99_us": _us(naive["step"], 99),
        "speedup": round(naive50 / p50, 1),
        "breakdown_p50_us": {k: _us(ours[k], 50) for k in ("estimator", "policy", "shield")},
        "breakdown_p99_us": {k: _us(ours[k], 99) for k in ("estimator", "policy", "shield")},
        "naive_shield_p50_us": _us(naive["shield"], 50),
        "before_two_state_filter": {
            "step_p50_us": _us(general["step"], 50),
            "step_p99_us": _us(general["step"], 99),
            "estimator_p50_us": _us(general["estimator"], 50),
        },
        "fixed_work_jitter": machine_jitter(),
        "steps": steps,
        "patient": "pavlides, 1 patient, 20 ms period, 10 LFP samples per period",
        "policy": "Actor 64x64 tanh behind LearnedController (torch, no grad, 1 thread)",
        "machine": machine(),
        "date": today(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--json", action="store_true", help="print the JSON summary last (always printed)"
    )
    ap.add_argument("--steps", type=int, default=10_000, help="device steps timed")
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration-s", type=float, default=20.0)
    ap.add_argument(
        "--save", action="store_true", help="append the result to benchmarks/results/loop.json"
    )
    args = ap.parse_args()
    res = run(args.steps, args.warmup, args.seed, args.calibration_s)
    if args.save:
        path = Path(__file__).parent / "results" / "loop.json"
        saved = json.loads(path.read_text()) if path.exists() else {"runs": []}
        saved["runs"].append(res)
        path.write_text(json.dumps(saved, indent=1) + "\n")
    b = res["breakdown_p50_us"]
    print(
        f"device step p50 {res['step_p50_us']} us, p99 {res['step_p99_us']} us "
        f"(estimator {b['estimator']}, policy {b['policy']}, shield {b['shield']} us p50); "
        f"with cvxpy p50 {res['naive_step_p50_us']} us: {res['speedup']}x"
    )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
