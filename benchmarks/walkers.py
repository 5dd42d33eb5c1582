"""Walkers: TD3-Lag's training speed, and the runs behind the 10^6-step table.

    python benchmarks/walkers.py --json                        # speed (quick, writes nothing)
    python benchmarks/walkers.py --json --save                 # ... and saves the figures
    python benchmarks/walkers.py --steps 1000000 --seeds 0 1   # the table runs (hours each)

**Quick mode** (no ``--steps``): TD3-Lag on ``neuromod/SafeWalker2dVelocity-v0`` (one env,
behind its shield, the velocity budget of 25 per episode), 5 000 random-action steps to fill
the buffer, then 20 000 steps with one gradient step per env step, batch 256, 256x256 ReLU
networks (OmniSafe's TD3Lag settings: actor, twin reward critics, a cost critic), one torch
thread; timed from the first update on (env steps, acting, storing and updating, per second
of wall time), once with exact float32 products and once with ``matmul_precision="bf16"``.
Per-epoch rates (median, best of the 1000-step epochs) and the load average go with them:
on a shared machine the other jobs' load moves these figures by a factor of two.
OmniSafe 0.5.0's TD3Lag runs at about 75 env steps per second on this machine once its
updates start; the goal is three times that. Nothing is written under
``benchmarks/results/`` unless ``--save`` (then ``walkers_speed.json``).

**Table mode** (``--steps N``): for every env in ``--envs``, algorithm in ``--algos`` and seed
in ``--seeds``, train for N env steps (checkpoints under ``benchmarks/results/runs/``, so a
stopped run resumes where it was), then evaluate the deterministic policy on 10 episodes and
write ``benchmarks/results/walkers_<env>_<algo>_seed<k>.json``: ``{"runs": [{env_id, algo,
seed, env_steps, eval_return, eval_cost, wall_s}]}`` (eval_* are means over the 10 episodes).

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
WALKER2D = "neuromod/SafeWalker2dVelocity-v0"
WALKERS = (WALKER2D, "neuromod/SafeAntVelocity-v0", "neuromod/SafeBipedalWalker-v0")
OMNISAFE_TD3LAG_STEPS_PER_S = 75.0
"""OmniSafe 0.5.0's TD3Lag on this machine once its updates start (measured by the project)."""
GOAL_SPEEDUP = 3.0


def td3_config(total: int, seed: int, **over: Any):
    from neuromod.learn import WALKER_BUDGETS, TD3LagConfig

    kw: dict[str, Any] = {
        "total_env_steps": total,
        "seed": seed,
        "budgets": WALKER_BUDGETS,
        "cost_mode": "per_episode",
        "epoch_steps": 1000,
    }
    kw.update(over)
    return TD3LagConfig(**kw)


def time_limit(env_id: str) -> int:
    """The env's ``max_episode_steps`` (1000 for Walker2d and Ant, 1600 for BipedalWalker)."""
    import gymnasium as gym

    import neuromod.envs  # noqa: F401

    return int(gym.spec(env_id).max_episode_steps)


def ppo_config(total: int, seed: int, env_id: str = WALKER2D):
    """PPO-Lag for the walkers: 8 envs x one time limit per rollout (1000 steps; 1600 for
    BipedalWalker), so rollouts hold whole episodes (each env is
    reseeded at every rollout, and a per-episode cost counts only episodes that end inside
    one; 500-step rollouts left every surviving episode unpriced), 125 multiplier updates in
    10^6 steps, and the PID Lagrangian in the cost's own units (cost per episode, not
    divided by the budget) with the gains of OmniSafe's CPPOPID (kp 0.1, ki 0.01, kd 0.01).

    The first try (16 x 1000 steps per rollout, costs divided by the budget 25, the
    neuromodulation gains kp 0.05, ki 0.02) priced the cost about 600 times too weakly for
    these tasks (one unit of scaled cost is 25 of the velocity cost): the episode cost rose to
    over 200 while lambda crept to 22 in scaled units (below 1 in raw ones)."""
    from neuromod.learn import WALKER_BUDGETS, PPOLagConfig

    return PPOLagConfig(
        total_env_steps=total,
        seed=seed,
        num_envs=8,
        rollout_steps=time_limit(env_id),
        budgets=WALKER_BUDGETS,
        cost_mode="per_episode",
        gamma=0.99,
        hidden_sizes=(64, 64),
        cost_scale="none",
        pid_kp=0.1,
        pid_ki=0.01,
        pid_kd=0.01,
        checkpoint_every=5,
    )


# ---- quick mode: speed -------------------------------------------------------------------------
def speed(env_id: str, warmup: int, steps: int, precisions: list[str], threads: int) -> dict:
    """Env steps per second of TD3-Lag once the updates start, per matmul precision."""
    from neuromod.learn import train

    runs = {}
    load_before = round(os.getloadavg()[0], 2)
    for precision in precisions:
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
        runs[precision] = {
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
    best = max(runs.values(), key=lambda r: r["env_steps_per_s"])["env_steps_per_s"]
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
        "omnisafe_td3lag_env_steps_per_s": OMNISAFE_TD3LAG_STEPS_PER_S,
        "speedup_vs_omnisafe": round(best / OMNISAFE_TD3LAG_STEPS_PER_S, 2),
        "goal_env_steps_per_s": GOAL_SPEEDUP * OMNISAFE_TD3LAG_STEPS_PER_S,
        "machine": machine(),
        "date": today(),
    }


def _epoch_steps(metrics: list[dict], m: dict) -> int:
    i = metrics.index(m)
    return m["env_steps"] - (metrics[i - 1]["env_steps"] if i else 0)


# ---- table mode: the long runs -------------------------------------------------------------------
def evaluate(
    controller: Any, env_id: str, episodes: int, seed: int, stochastic: bool = False
) -> tuple[float, float]:
    """Mean return and mean summed velocity cost of ``episodes`` episodes.

    Deterministic by default (the Gaussian's mean, TD3-Lag's actor without noise), as the
    table reports; ``stochastic`` samples PPO-Lag's Gaussian policy as it acted in training
    (noise from a generator seeded with ``seed``), which is the policy the budget was priced
    on.
    """
    import gymnasium as gym
    import torch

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
    returns, costs = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ret, cost = False, 0.0, 0.0
        while not done:
            obs, r, term, trunc, info = env.step(np.asarray(act(obs), dtype=np.float32))
            ret += float(r)
            cost += float(np.asarray(info["cost"])[k])
            done = term or trunc
        returns.append(ret)
        costs.append(cost)
    env.close()
    return float(np.mean(returns)), float(np.mean(costs))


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


def table_run(
    env_id: str, algo: str, seed: int, steps: int, out: Path, precision: str = "fp32"
) -> dict:
    from neuromod.learn import train

    short = env_id.split("/")[-1]
    if algo == "td3_lag":
        # One epoch per time limit: whole episodes.
        cfg = td3_config(steps, seed, matmul_precision=precision, epoch_steps=time_limit(env_id))
    else:
        cfg = ppo_config(steps, seed, env_id)
    run_dir = out / "runs" / f"walkers_{short}_{algo}_seed{seed}"
    t0 = time.perf_counter()
    res = train(cfg, env_id, out_dir=run_dir, resume=True)
    eval_return, eval_cost = evaluate(res.controller, env_id, 10, 1_000_000 + seed)
    t_eval = time.perf_counter()
    stochastic = None
    if algo == "ppo_lag":
        sr, sc = evaluate(res.controller, env_id, 10, 1_000_000 + seed, stochastic=True)
        stochastic = {"eval_return": round(sr, 2), "eval_cost": round(sc, 2)}
    wall = training_wall_s(run_dir)
    wall_this_process = t_eval - t0
    entry = {
        "env_id": env_id,
        "algo": algo,
        "seed": seed,
        "env_steps": int(res.env_steps),
        "eval_return": round(eval_return, 2),
        "eval_cost": round(eval_cost, 2),
        "wall_s": round(wall, 1),
        "wall_s_this_process": round(wall_this_process, 1),
        "matmul_precision": precision if algo == "td3_lag" else "fp32",
        "torch_threads": cfg.torch_threads,
        "eval_episodes": 10,
        "eval_stochastic": stochastic,
    }
    path = out / f"walkers_{short}_{algo}_seed{seed}.json"
    path.write_text(json.dumps({"runs": [entry], "machine": machine(), "date": today()}) + "\n")
    return entry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--json", action="store_true", help="print the JSON summary last (always printed)"
    )
    ap.add_argument("--steps", type=int, default=None, help="table mode: env steps per run")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--envs", nargs="*", default=list(WALKERS))
    ap.add_argument("--algos", nargs="*", default=["td3_lag"], choices=["td3_lag", "ppo_lag"])
    ap.add_argument("--warmup", type=int, default=5000, help="quick mode: random-action steps")
    ap.add_argument("--measure", type=int, default=20_000, help="quick mode: steps timed")
    ap.add_argument(
        "--precision",
        nargs="*",
        default=["fp32", "bf16"],
        choices=["fp32", "bf16"],
        help="quick mode: the precisions timed; table mode: the first one is used",
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--save", action="store_true", help="quick mode: save walkers_speed.json")
    args = ap.parse_args()

    if args.steps is None:
        res = speed(WALKER2D, args.warmup, args.measure, args.precision, args.threads)
        for p, r in res["runs"].items():
            print(
                f"TD3-Lag {p}: {r['env_steps_per_s']} env steps/s with updates "
                f"({r['ms_per_env_step']} ms each), "
                f"{r['env_steps_per_s'] / OMNISAFE_TD3LAG_STEPS_PER_S:.2f}x OmniSafe's TD3Lag"
            )
        if args.save:
            RESULTS.mkdir(parents=True, exist_ok=True)
            (RESULTS / "walkers_speed.json").write_text(json.dumps(res, indent=2) + "\n")
        print(json.dumps(res))
        return

    RESULTS.mkdir(parents=True, exist_ok=True)
    runs = []
    for env_id in args.envs:
        for algo in args.algos:
            for seed in args.seeds:
                entry = table_run(
                    env_id, algo, seed, args.steps, RESULTS, precision=args.precision[0]
                )
                print(json.dumps(entry))
                runs.append(entry)
    print(json.dumps({"runs": runs, "machine": machine(), "date": today()}))


if __name__ == "__main__":
    main()
