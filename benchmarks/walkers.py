"""Walkers: TD3-Lag's training speed beside OmniSafe's, and the runs behind the seed table.

    python benchmarks/walkers.py --json                        # speed, with OmniSafe, same run
    python benchmarks/walkers.py --json --save                 # ... and saves the figures
    python benchmarks/walkers.py --json --algos ppo_lag --measure 40000   # PPO-Lag's, the same
    python benchmarks/walkers.py --steps 1000000 --seeds 0 1 2 --algos ppo_lag   # table runs

**Quick mode** (no ``--steps``): TD3-Lag on ``neuromod/SafeWalker2dVelocity-v1`` (gymnasium's
Walker2d-v4, as Safety-Gymnasium's SafetyWalker2dVelocity-v1; one env, behind its shield,
the velocity budget of 25 per episode), ``--warmup`` random-action steps to fill the buffer,
then ``--measure`` steps with one gradient step per env step, batch 256, 256x256 ReLU
networks (OmniSafe's TD3Lag settings: actor, twin reward critics, a cost critic), one torch
thread; timed from the first update on. In the same invocation, OmniSafe 0.5.0's own TD3Lag
runs on SafetyWalker2dVelocity-v1 with the same warm-up, steps and thread count
(``../shared/anchors/omnisafe_speed.py`` in the venv ``../shared/anchors/omnisafe-venv.sh``
builds; ``--omnisafe-python``), between two timings of ours, so the ratio compares runs that
shared the machine's state. The FLOPs of one TD3 step (counted from the layer sizes) over its
time give the fraction of the CPU's fp32 peak the step reaches. Nothing is written under
``benchmarks/results/`` unless ``--save`` (then ``walkers_speed.json``).

**Table mode** (``--steps N``): for every env in ``--envs`` (default: the v4-based ids that
match Safety-Gymnasium), algorithm in ``--algos`` and seed in ``--seeds``, train for N env
steps (checkpoints under ``benchmarks/results/runs/``, so a stopped run resumes where it
was), then evaluate the deterministic policy on 10 episodes and write
``benchmarks/results/walkers_<env>_<algo>_seed<k>.json``: per run the final evaluation (mean
and std of return, cost and episode length, and the cost's 95 % upper bound), the verdict
(within budget only if the cost's upper bound is at most 25 **and** the episodes run to at
least 95 % of the time limit), the learning curve (noise-free evaluations at least every 2 %
of training: env steps, return, cost, length, with the training episodes' cost and return
since the previous point and every lambda), the config, the commit and the wall time.

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import commit, machine, today  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
WALKER2D = "neuromod/SafeWalker2dVelocity-v1"
ANT = "neuromod/SafeAntVelocity-v1"
WALKERS = (WALKER2D, ANT)
"""The table's envs: gymnasium's v4 Walker2d and Ant, as Safety-Gymnasium's velocity tasks."""
ALL_WALKERS = (
    *WALKERS,
    "neuromod/SafeWalker2dVelocity-v0",
    "neuromod/SafeAntVelocity-v0",
    "neuromod/SafeBipedalWalker-v0",
)
SAFETY_GYMNASIUM = {WALKER2D: "SafetyWalker2dVelocity-v1", ANT: "SafetyAntVelocity-v1"}
OMNISAFE_PYTHON = Path.home() / ".cache" / "omnisafe-venv" / "bin" / "python"
ANCHOR_SCRIPT = ROOT.parent / "shared" / "anchors" / "omnisafe_speed.py"
GOAL_SPEEDUP = 3.0
COST_LIMIT = 25.0
FULL_LENGTH = 0.95
"""A gait counts as full length when its evaluation episodes last at least this fraction of
the time limit (a policy that falls is not "within budget", whatever its cost)."""
CURVE_POINTS = 50
"""Noise-free evaluations per run: one every 2 % of training."""


PRICES = ("ours", "omnisafe")
"""How TD3-Lag's multiplier moves. "ours": the defaults (PID Lagrangian in budget units,
error clipped to [-1, 1], integral anti-windup) on the mean cost of the last 10 episodes; "omnisafe": OmniSafe 0.5.0's TD3Lag rule
(Adam on lambda from 0.001 in the cost's own units, after 100 epochs of 2 000 steps,
J_c the mean of the last 10 episodes; OmniSafe steps lambda by 1e-5 at every one of the
epoch's gradient steps, which with an Adam step of about lr per call is one step of
1e-5 x 1 000 = 0.01 per 1 000-step epoch here)."""


def td3_config(total: int, seed: int, price: str = "ours", **over: Any):
    from neuromod.learn import WALKER_BUDGETS, TD3LagConfig

    kw: dict[str, Any] = {
        "total_env_steps": total,
        "seed": seed,
        "budgets": WALKER_BUDGETS,
        "cost_mode": "per_episode",
        "epoch_steps": 1000,
    }
    if price == "ours":
        kw["cost_window"] = 10  # benchmarks/price.py: the window halves the clip's noise bias
    if price == "omnisafe":
        kw.update(
            accountant="dual_ascent",
            lambda_optimizer="adam",
            lambda_lr=0.01,
            lambda_init=0.001,
            lambda_warmup=200,
            cost_window=10,
            cost_scale="none",
            lambda_error_clip=None,
        )
    kw.update(over)
    return TD3LagConfig(**kw)


def time_limit(env_id: str) -> int:
    """The env's ``max_episode_steps`` (1000 for Walker2d and Ant, 1600 for BipedalWalker)."""
    import gymnasium as gym

    import neuromod.envs  # noqa: F401

    return int(gym.spec(env_id).max_episode_steps)


def ppo_config(
    total: int,
    seed: int,
    env_id: str = WALKER2D,
    price_policy: str = "behaviour",
    budget_margin: float = 0.0,
):
    """PPO-Lag for the walkers: 8 envs x one time limit per rollout (1000 steps; 1600 for
    BipedalWalker), so rollouts hold whole episodes (each env is
    reseeded at every rollout, and a per-episode cost counts only episodes that end inside
    one; 500-step rollouts left every surviving episode unpriced), 125 multiplier updates in
    10^6 steps, and the PID Lagrangian in the cost's own units (cost per episode, not
    divided by the budget) with the gains of OmniSafe's CPPOPID (kp 0.1, ki 0.01, kd 0.01).

    The first try (16 x 1000 steps per rollout, costs divided by the budget 25, the
    neuromodulation gains kp 0.05, ki 0.02) priced the cost about 600 times too weakly for
    these tasks (one unit of scaled cost is 25 of the velocity cost): the episode cost rose to
    over 200 while lambda crept to 22 in scaled units (below 1 in raw ones).

    ``price_policy="deterministic"``: the multiplier moves on two noise-free episodes per
    update (run before it, with the rollout's policy), the policy the table evaluates; the
    learning curve then has a point every update. ``budget_margin``: the price aims that
    fraction inside the budget (the verdict is on the 10 episodes' upper bound, a few cost
    units above their mean)."""
    from neuromod.learn import WALKER_BUDGETS, PPOLagConfig

    limit = time_limit(env_id)
    n_updates = math.ceil(total / (8 * limit))
    return PPOLagConfig(
        total_env_steps=total,
        seed=seed,
        num_envs=8,
        rollout_steps=limit,
        budgets=WALKER_BUDGETS,
        cost_mode="per_episode",
        gamma=0.99,
        hidden_sizes=(64, 64),
        cost_scale="none",
        pid_kp=0.1,
        pid_ki=0.01,
        pid_kd=0.01,
        # The symmetric error in raw units: +-d is +-1 in budget units.
        lambda_error_clip=WALKER_BUDGETS["velocity"],
        checkpoint_every=5,
        eval_every=1 if price_policy == "deterministic" else max(1, n_updates // CURVE_POINTS),
        eval_episodes=2,
        price_policy=price_policy,
        budget_margin=budget_margin,
    )


# ---- quick mode: speed -------------------------------------------------------------------------
def td3_step_flops(obs_dim: int, act_dim: int, hidden: int = 256, batch: int = 256) -> float:
    """Floating-point operations of one TD3-Lag gradient step with one cost critic, from the
    layer sizes (a dense layer of n_in x n_out costs 2 n_in n_out per sample forward and
    twice that backward, weights and inputs), per env step at one update per step:

    - critic step: target actor forward, 3 target critics forward (2 twins at a~', the cost
      critic at mu'), 3 critics forward and backward (weights only for the first layer);
    - actor step (every 2nd): actor forward and backward, 2 critics (Q_1, Q_c) forward and
      backward to the action (no weight gradients), the Polyak step (negligible).
    """

    def mlp(sizes: list[int]) -> float:
        return float(sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=False)))

    actor = mlp([obs_dim, hidden, hidden, act_dim])
    critic = mlp([obs_dim + act_dim, hidden, hidden, 1])
    critic_step = actor + 3 * critic + 3 * critic * 3  # targets; forward + 2x backward
    actor_step = 3 * actor + 2 * critic * 3
    return batch * (critic_step + actor_step / 2)


def fp32_peak_gflops() -> float | None:
    """One core's fp32 peak: FMA units x 8 lanes (AVX2) or 16 (AVX-512) x 2 x clock (from
    /proc/cpuinfo's MHz): 2 FMA units per core, as on Zen 3 and Xeon."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    mhz = [float(line.split(":")[1]) for line in info.splitlines() if line.startswith("cpu MHz")]
    if not mhz:
        return None
    lanes = 16 if " avx512f" in info else 8
    return 2 * lanes * 2 * mhz[0] / 1e3


def omnisafe_speed(
    python: Path, env_id: str, warmup: int, steps: int, threads: int, algo: str = "TD3Lag"
) -> dict:
    """OmniSafe 0.5.0's ``algo`` timed by the anchor script, in its own venv (one JSON line);
    on-policy algorithms ignore ``warmup`` and time ``steps`` in epochs of 20 000."""
    if not python.exists() or not ANCHOR_SCRIPT.exists():
        raise SystemExit(
            f"benchmarks/walkers.py: --omnisafe-python {python} or {ANCHOR_SCRIPT} not found "
            "(build it with ../shared/anchors/omnisafe-venv.sh; or pass --no-omnisafe)"
        )
    cmd = [str(python), str(ANCHOR_SCRIPT), "--algo", algo, "--env", SAFETY_GYMNASIUM[env_id]]
    cmd += ["--warmup", str(warmup), "--steps", str(steps), "--threads", str(threads)]
    if algo == "PPOLag":
        cmd += ["--epoch", "20000"]  # PPOLag's own steps_per_epoch
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def speed(
    env_id: str,
    warmup: int,
    steps: int,
    precisions: list[str],
    threads: int,
    omnisafe_python: Path | None,
) -> dict:
    """Env steps per second of TD3-Lag once the updates start, per matmul precision, with
    OmniSafe's TD3Lag timed between two timings of ours (same warm-up, steps, threads)."""
    runs: dict[str, Any] = {}
    load_before = round(os.getloadavg()[0], 2)
    anchor = None
    for i, precision in enumerate([precisions[0], *precisions]):
        key = precision if i else f"{precision}_before_omnisafe"
        runs[key] = _time_ours(env_id, warmup, steps, precision, threads)
        if i == 0 and omnisafe_python is not None:
            anchor = omnisafe_speed(omnisafe_python, env_id, warmup, steps, threads)
    first = precisions[0]
    ours = [runs[f"{first}_before_omnisafe"]["env_steps_per_s"], runs[first]["env_steps_per_s"]]
    best = max(r["env_steps_per_s"] for r in runs.values())
    import gymnasium as gym

    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    flops = td3_step_flops(obs_dim, act_dim)
    peak = fp32_peak_gflops()
    ms = runs[first]["ms_per_env_step"]
    ratio = None if anchor is None else round(float(np.mean(ours)) / anchor["env_steps_per_s"], 2)
    return {
        "env_id": env_id,
        "algo": "td3_lag",
        "warmup_env_steps": warmup,
        "updates_per_env_step": 1.0,
        "batch_size": 256,
        "hidden_sizes": [256, 256],
        "torch_threads": threads,
        "load_average_1min_before": load_before,
        "runs": runs,
        "env_steps_per_s": best,
        "env_steps_per_s_fp32": runs.get("fp32", {}).get("env_steps_per_s"),
        "omnisafe": anchor,
        "speedup_vs_omnisafe_same_run": ratio,
        "speedup_basis": (
            f"mean of our two {first} timings (before and after OmniSafe's) over OmniSafe's"
        ),
        "goal_speedup": GOAL_SPEEDUP,
        "flops_per_env_step": flops,
        "gflops_per_s": round(flops / (ms * 1e-3) / 1e9, 2),
        "fp32_peak_gflops_one_core": None if peak is None else round(peak, 1),
        "fraction_of_peak": None if peak is None else round(flops / (ms * 1e-3) / 1e9 / peak, 3),
        "machine": machine(),
        "date": today(),
    }


def ppo_speed(env_id: str, steps: int, threads: int, omnisafe_python: Path | None) -> dict:
    """PPO-Lag's env steps per second over whole updates (collecting and updating: the
    table's configuration, 8 envs x 1000 steps per rollout), with OmniSafe's PPOLag (its own
    defaults: one env, 20 000-step epochs of 40 minibatch passes of 64) timed between two
    timings of ours, the same env steps each."""
    from neuromod.learn import train

    def ours() -> dict:
        cfg = ppo_config(steps, 0, env_id)
        cfg = type(cfg).from_dict({**cfg.to_dict(), "torch_threads": threads, "eval_every": 0})
        res = train(cfg, env_id)
        wall = sum(_epoch_steps(res.metrics, m) / m["steps_per_s"] for m in res.metrics)
        return {"env_steps_per_s": round(res.env_steps / wall, 1), "env_steps": res.env_steps}

    load_before = round(os.getloadavg()[0], 2)
    before = ours()
    anchor = (
        None
        if omnisafe_python is None
        else omnisafe_speed(omnisafe_python, env_id, 0, steps, threads, algo="PPOLag")
    )
    after = ours()
    mean = float(np.mean([before["env_steps_per_s"], after["env_steps_per_s"]]))
    return {
        "env_id": env_id,
        "algo": "ppo_lag",
        "torch_threads": threads,
        "load_average_1min_before": load_before,
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "runs": {"ours_before_omnisafe": before, "ours": after},
        "omnisafe": anchor,
        "speedup_vs_omnisafe_same_run": None
        if anchor is None
        else round(mean / anchor["env_steps_per_s"], 2),
        "speedup_basis": "mean of our two timings (before and after OmniSafe's) over OmniSafe's",
        "goal_speedup": GOAL_SPEEDUP,
        "machine": machine(),
        "date": today(),
    }


def _time_ours(env_id: str, warmup: int, steps: int, precision: str, threads: int) -> dict:
    """One timing of our TD3-Lag (see ``speed``)."""
    from neuromod.learn import train

    cfg = td3_config(
        warmup + steps,
        0,
        learning_starts=warmup,
        matmul_precision=precision,
        torch_threads=threads,
    )
    res = train(cfg, env_id)
    # Epochs that began with the buffer warm: every one of their steps updates.
    after = [m for m in res.metrics if m["env_steps"] - _epoch_steps(res.metrics, m) >= warmup]
    before = [m for m in res.metrics if m["gradient_steps"] == 0]
    n_steps = sum(_epoch_steps(res.metrics, m) for m in after)
    wall = sum(_epoch_steps(res.metrics, m) / m["steps_per_s"] for m in after)
    warm = sum(_epoch_steps(res.metrics, m) / m["steps_per_s"] for m in before)
    rates = [m["steps_per_s"] for m in after]
    return {
        "env_steps_per_s": round(n_steps / wall, 1),
        "epoch_env_steps_per_s_median": round(float(np.median(rates)), 1),
        "epoch_env_steps_per_s_best": round(float(np.max(rates)), 1),
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "ms_per_env_step": round(1e3 * wall / n_steps, 2),
        "gradient_steps": int(sum(m["gradient_steps"] for m in after)),
        "measured_env_steps": int(n_steps),
        "random_action_env_steps_per_s": round(
            sum(_epoch_steps(res.metrics, m) for m in before) / warm, 1
        )
        if before
        else None,
        "last_episode_return": after[-1]["episode_return"],
    }


def _epoch_steps(metrics: list[dict], m: dict) -> int:
    i = metrics.index(m)
    return m["env_steps"] - (metrics[i - 1]["env_steps"] if i else 0)


# ---- table mode: the long runs -------------------------------------------------------------------
def evaluate(
    controller: Any, env_id: str, episodes: int, seed: int, stochastic: bool = False
) -> dict[str, float]:
    """Mean and std of return, summed velocity cost and length over ``episodes`` episodes,
    with the cost's one-sided 95 % upper bound (Student t over the episodes).

    Deterministic by default (the Gaussian's mean, TD3-Lag's actor without noise), as the
    table reports; ``stochastic`` samples PPO-Lag's Gaussian policy as it acted in training
    (noise from a generator seeded with ``seed``), which is the policy the budget was priced
    on.
    """
    import gymnasium as gym
    import torch
    from scipy import stats

    import neuromod.envs  # noqa: F401

    act = controller.act
    if stochastic:
        gen = torch.Generator().manual_seed(seed)
        actor = controller.actor

        def act(obs: np.ndarray) -> np.ndarray:
            o = controller.normalize(np.asarray(obs, dtype=np.float64).reshape(1, -1))
            x = torch.from_numpy(o.astype(np.float32))
            noise = torch.randn((1, controller.n_channels), generator=gen)
            return actor.sample(x, noise)[2].numpy()[0]

    env = gym.make(env_id)
    k = list(env.metadata["cost_names"]).index("velocity")
    returns, costs, lengths = [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ret, cost, n = False, 0.0, 0.0, 0
        while not done:
            obs, r, term, trunc, info = env.step(np.asarray(act(obs), dtype=np.float32))
            ret += float(r)
            cost += float(np.asarray(info["cost"])[k])
            n += 1
            done = term or trunc
        returns.append(ret)
        costs.append(cost)
        lengths.append(n)
    env.close()
    c = np.asarray(costs)
    sem = float(c.std(ddof=1) / math.sqrt(len(c))) if len(c) > 1 else 0.0
    t95 = float(stats.t.ppf(0.95, len(c) - 1)) if len(c) > 1 else 0.0
    return {
        "episodes": episodes,
        "return_mean": round(float(np.mean(returns)), 2),
        "return_std": round(float(np.std(returns)), 2),
        "cost_mean": round(float(c.mean()), 2),
        "cost_std": round(float(c.std()), 2),
        "cost_upper_95": round(float(c.mean()) + t95 * sem, 2),
        "length_mean": round(float(np.mean(lengths)), 1),
        "length_std": round(float(np.std(lengths)), 1),
    }


def verdict(ev: dict[str, float], limit: int) -> dict[str, Any]:
    """Within budget: the cost's 95 % upper bound at most 25 and a full-length gait."""
    full = ev["length_mean"] >= FULL_LENGTH * limit
    inside = ev["cost_upper_95"] <= COST_LIMIT
    return {
        "cost_limit": COST_LIMIT,
        "cost_within_limit_upper_95": bool(inside),
        "full_length": bool(full),
        "within_budget": bool(inside and full),
    }


def learning_curve(metrics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One point per noise-free evaluation in ``metrics``: env steps, the evaluation's
    return, cost and length (means over its episodes), the training episodes' mean return
    and cost since the previous point, and every lambda."""
    curve, ret, cost = [], [], []
    for m in metrics:
        n = m.get("episodes") or 0
        if n and m.get("episode_return") is not None:
            ret.append((m["episode_return"], n))
            cost.append((m["episode_cost"]["velocity"], n))
        ev = m.get("eval")
        if not ev:
            continue
        curve.append(
            {
                "env_steps": m["env_steps"],
                "eval_return": round(ev["return_mean"], 2),
                "eval_cost": round(ev["cost_mean"]["velocity"], 2),
                "eval_length": round(ev["length_mean"], 1),
                "train_episode_return": _weighted_mean(ret),
                "train_episode_cost": _weighted_mean(cost),
                "lambda": {k: round(v, 5) for k, v in m["lambda"].items()},
            }
        )
        ret, cost = [], []
    return curve


def _weighted_mean(xs: list[tuple[float, int]]) -> float | None:
    """The mean of per-update means, each weighted by its episode count (None: none)."""
    w = sum(k for _, k in xs)
    return round(sum(x * k for x, k in xs) / w, 2) if w else None


def lambda_trajectory(metrics: list[dict[str, Any]], points: int = 200) -> list[list[float]]:
    """``[env_steps, lambda...]`` at about ``points`` evenly spaced updates (and the last)."""
    step = max(1, len(metrics) // points)
    keep = [*metrics[step - 1 :: step]]
    if metrics and (not keep or keep[-1] is not metrics[-1]):
        keep.append(metrics[-1])
    return [[m["env_steps"], *(round(v, 5) for v in m["lambda"].values())] for m in keep]


def training_wall_s(run_dir: Path) -> float:
    """Training time summed over the run's epochs, across resumes (from ``metrics.jsonl``).

    A run stopped between checkpoints repeats its last epochs when it resumes; each epoch is
    counted once (its last record), so the figure is what an uninterrupted run would take.
    """
    per_epoch: dict[int, float] = {}
    prev_steps: dict[int, int] = {}
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines if line.strip()]
    for m in records:
        prev_steps[m["update"]] = m["env_steps"]
    for m in records:
        rate = m.get("steps_per_s")
        steps = m["env_steps"] - prev_steps.get(m["update"] - 1, 0)
        if rate:
            per_epoch[m["update"]] = steps / rate
    return float(sum(per_epoch.values()))


class _Paused(Exception):
    """A campaign's run stopped at a checkpoint on its time budget (it resumes from there)."""

    def __init__(self, update: int, env_steps: int) -> None:
        super().__init__(update, env_steps)
        self.update, self.env_steps = update, env_steps


def table_run(
    env_id: str,
    algo: str,
    seed: int,
    steps: int,
    out: Path,
    precision: str = "fp32",
    price: str = "ours",
    price_policy: str = "behaviour",
    code_commit: str | None = None,
    budget_margin: float = 0.0,
    runs_dir: Path | None = None,
    stop_after_s: float | None = None,
) -> dict | None:
    """One table run; ``code_commit``: the commit the process started from (its code is what
    ran, whatever the tree holds by the time the run ends). ``runs_dir``: where the run's
    checkpoint folder goes (default ``out/runs``, ignored by git; a campaign's folder is
    committed, so the next session resumes it). ``stop_after_s``: stop at the first
    checkpoint after this many seconds of this process and return None (the run resumes
    from it)."""
    from neuromod.learn import train

    short = env_id.split("/")[-1]
    limit = time_limit(env_id)
    tag = ""
    if algo == "td3_lag":
        # One epoch per time limit: whole episodes; a noise-free evaluation every 2 %.
        n_epochs = math.ceil(steps / limit)
        cfg = td3_config(
            steps,
            seed,
            price,
            matmul_precision=precision,
            epoch_steps=limit,
            eval_every=max(1, n_epochs // CURVE_POINTS) if price_policy == "behaviour" else 1,
            eval_episodes=1,
            price_policy=price_policy,
        )
        tag = "" if (price, price_policy) == ("ours", "behaviour") else f"_{price}_{price_policy}"
    else:
        cfg = ppo_config(steps, seed, env_id, price_policy, budget_margin)
        tag = "" if price_policy == "behaviour" else f"_{price_policy}"
        if budget_margin:
            tag += f"_margin{budget_margin:g}"
    if steps != 1_000_000:  # the table's 10^6 runs keep their plain names
        tag += f"_{steps / 1e6:g}M"
    name = f"walkers_{short}_{algo}{tag}_seed{seed}"
    run_dir = (out / "runs" if runs_dir is None else runs_dir) / name
    t0 = time.perf_counter()
    progress = None
    if stop_after_s is not None:
        every = max(1, cfg.checkpoint_every)

        def progress(m: dict[str, Any]) -> None:
            done = int(m["update"]) + 1
            if done % every == 0 and time.perf_counter() - t0 > stop_after_s:
                raise _Paused(done, int(m["env_steps"]))

    try:
        res = train(cfg, env_id, out_dir=run_dir, resume=True, progress=progress)
    except _Paused as p:
        print(json.dumps({"paused": name, "update": p.update, "env_steps": p.env_steps}))
        return None
    final = evaluate(res.controller, env_id, 10, 1_000_000 + seed)
    t_eval = time.perf_counter()
    stochastic = None
    if algo == "ppo_lag":
        stochastic = evaluate(res.controller, env_id, 10, 1_000_000 + seed, stochastic=True)
    entry = {
        "env_id": env_id,
        "algo": algo,
        "price": price if algo == "td3_lag" else "ours",
        "price_policy": price_policy,
        "seed": seed,
        "env_steps": int(res.env_steps),
        "final_eval": final,
        "verdict": verdict(final, limit),
        "eval_stochastic": stochastic,
        "curve": learning_curve(res.metrics),
        "lambda_trajectory": lambda_trajectory(res.metrics),
        "wall_s": round(training_wall_s(run_dir), 1),
        "wall_s_this_process": round(t_eval - t0, 1),
        "matmul_precision": precision if algo == "td3_lag" else "fp32",
        "torch_threads": cfg.torch_threads,
        "config": cfg.to_dict(),
        "commit": code_commit,
    }
    path = out / f"{name}.json"
    path.write_text(json.dumps({"runs": [entry], "machine": machine(), "date": today()}) + "\n")
    return entry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--json", action="store_true", help="print the JSON summary last (always printed)"
    )
    ap.add_argument("--steps", type=int, default=None, help="table mode: env steps per run")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--envs", nargs="*", default=list(WALKERS), choices=list(ALL_WALKERS))
    ap.add_argument("--algos", nargs="*", default=["td3_lag"], choices=["td3_lag", "ppo_lag"])
    ap.add_argument("--price", default="ours", choices=list(PRICES), help="TD3-Lag's rule")
    ap.add_argument(
        "--price-policy",
        default="behaviour",
        choices=["behaviour", "deterministic"],
        help="price the exploring episodes or noise-free ones (TD3-Lag: one per epoch; "
        "PPO-Lag: two per update)",
    )
    ap.add_argument(
        "--budget-margin",
        type=float,
        default=0.0,
        help="PPO-Lag: the price aims this fraction inside the budget",
    )
    ap.add_argument(
        "--campaign",
        type=Path,
        default=None,
        help="table mode: the runs' checkpoint folders go here (committed, so a later "
        "session resumes them) instead of benchmarks/results/runs/",
    )
    ap.add_argument(
        "--stop-after-s",
        type=float,
        default=None,
        help="table mode: stop at the first checkpoint after this many seconds (resumable)",
    )
    ap.add_argument("--warmup", type=int, default=5000, help="quick mode: random-action steps")
    ap.add_argument("--measure", type=int, default=6000, help="quick mode: steps timed")
    ap.add_argument(
        "--precision",
        nargs="*",
        default=["fp32"],
        choices=["fp32", "bf16"],
        help="quick mode: the precisions timed; table mode: the first one is used",
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--omnisafe-python", type=Path, default=OMNISAFE_PYTHON)
    ap.add_argument("--no-omnisafe", action="store_true", help="quick mode: ours alone")
    ap.add_argument("--save", action="store_true", help="quick mode: save walkers_speed.json")
    args = ap.parse_args()

    if args.steps is None and args.algos == ["ppo_lag"]:
        anchor = None if args.no_omnisafe else args.omnisafe_python
        res = ppo_speed(args.envs[0], args.measure, args.threads, anchor)
        print(f"PPO-Lag: {res['runs']}; OmniSafe PPOLag: {res['omnisafe']}")
        if args.save:
            RESULTS.mkdir(parents=True, exist_ok=True)
            (RESULTS / "walkers_speed_ppo.json").write_text(json.dumps(res, indent=2) + "\n")
        print(json.dumps(res))
        return
    if args.steps is None:
        anchor = None if args.no_omnisafe else args.omnisafe_python
        res = speed(WALKER2D, args.warmup, args.measure, args.precision, args.threads, anchor)
        for p, r in res["runs"].items():
            print(f"TD3-Lag {p}: {r['env_steps_per_s']} env steps/s ({r['ms_per_env_step']} ms)")
        if res["omnisafe"]:
            print(
                f"OmniSafe TD3Lag: {res['omnisafe']['env_steps_per_s']} env steps/s; "
                f"ours {res['speedup_vs_omnisafe_same_run']}x, same run"
            )
        if args.save:
            RESULTS.mkdir(parents=True, exist_ok=True)
            (RESULTS / "walkers_speed.json").write_text(json.dumps(res, indent=2) + "\n")
        print(json.dumps(res))
        return

    RESULTS.mkdir(parents=True, exist_ok=True)
    started_at = commit()
    t_start = time.perf_counter()
    runs = []
    for env_id in args.envs:
        for algo in args.algos:
            for seed in args.seeds:
                entry = table_run(
                    env_id,
                    algo,
                    seed,
                    args.steps,
                    RESULTS,
                    precision=args.precision[0],
                    price=args.price,
                    price_policy=args.price_policy,
                    code_commit=started_at,
                    budget_margin=args.budget_margin,
                    runs_dir=args.campaign,
                    stop_after_s=None
                    if args.stop_after_s is None
                    else args.stop_after_s - (time.perf_counter() - t_start),
                )
                if entry is None:  # paused on the time budget: the rest waits too
                    print(json.dumps({"runs": runs, "paused": True, "machine": machine()}))
                    return
                print(json.dumps({k: v for k, v in entry.items() if k not in ("curve", "config")}))
                runs.append({k: entry[k] for k in ("env_id", "algo", "seed", "final_eval")})
    print(json.dumps({"runs": runs, "machine": machine(), "date": today()}))


if __name__ == "__main__":
    main()
