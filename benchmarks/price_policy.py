"""Which episodes should TD3-Lag's price move on: the exploring ones or noise-free ones?

    python benchmarks/price_policy.py --json

TD3-Lag on ``neuromod/LinearBiomarker-v0`` (16 patients, 5 s episodes, an energy budget of
0.1 that the reward does not pay for, so only the price holds it; the settings of
``tests/test_learn_td3.py``'s budget test, with exploration noise 0.3, which makes the
exploring policy's energy differ from the noise-free one's), once with
``price_policy="behaviour"`` (J_c from the epoch's exploring transitions) and once with
``"deterministic"`` (J_c from one noise-free evaluation episode of all 16 patients per
epoch), over ``--seeds`` seeds. Judged on what is deployed: the noise-free policy's energy
over the last 20 epochs (each epoch's evaluation), against the budget. Prints one JSON object
last: per mode, per seed and the mean and std over seeds of that energy, the exploring
policy's, lambda, and the fraction of seeds whose noise-free energy is within 5 % of the
budget or under it.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
import warnings
from functools import cache

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402

BUDGET, TAIL = 0.1, 20


@cache
def cohort(n: int = 16):
    import gymnasium as gym

    import neuromod.envs  # noqa: F401

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0", num_envs=n, calibration_s=8.0, episode_s=5.0
        )


def run(mode: str, seed: int) -> dict[str, float]:
    from neuromod.learn import TD3LagConfig, train

    cfg = TD3LagConfig(
        total_env_steps=16 * 50 * 60,
        num_envs=16,
        epoch_steps=50,
        learning_starts=1600,
        batch_size=128,
        hidden_sizes=(64, 64),
        updates_per_step=2 / 16,
        gamma=0.95,
        tau=0.05,
        actor_lr=1e-3,
        critic_lr=1e-3,
        exploration_noise=0.3,
        accountant="pid",
        pid_kp=0.02,
        pid_ki=0.005,
        pid_kd=0.0,
        seed=seed,
        budgets={"energy": BUDGET, "side_effect": 1.0, "over_suppression": 1.0},
        price_policy=mode,
        eval_every=1,
        eval_episodes=1,
    )
    t0 = time.perf_counter()
    res = train(cfg, lambda: copy.deepcopy(cohort()))
    tail = res.metrics[-TAIL:]
    # the evaluation's episode energy is a sum over its 250 periods: per step, as the budget
    noise_free = [m["eval"]["cost_mean"]["energy"] / m["eval"]["length_mean"] for m in tail]
    return {
        "noise_free_energy": float(np.mean(noise_free)),
        "exploring_energy": float(np.mean([m["cost_per_step"]["energy"] for m in tail])),
        "lambda": float(np.mean([m["lambda"]["energy"] for m in tail])),
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed)")
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    out = {}
    for mode in ("behaviour", "deterministic"):
        rs = [run(mode, s) for s in range(args.seeds)]
        nf = np.array([r["noise_free_energy"] for r in rs])
        out[mode] = {
            "per_seed": rs,
            "noise_free_energy_mean": round(float(nf.mean()), 4),
            "noise_free_energy_std": round(float(nf.std()), 4),
            "exploring_energy_mean": round(float(np.mean([r["exploring_energy"] for r in rs])), 4),
            "lambda_mean": round(float(np.mean([r["lambda"] for r in rs])), 4),
            "held_fraction": float(np.mean(nf <= 1.05 * BUDGET)),
            "mean_abs_gap": round(float(np.mean(np.abs(nf - BUDGET))), 4),
        }
        o = out[mode]
        print(
            f"{mode:>13}: noise-free energy {o['noise_free_energy_mean']} ± "
            f"{o['noise_free_energy_std']} (budget {BUDGET}), exploring "
            f"{o['exploring_energy_mean']}, lambda {o['lambda_mean']}, held on "
            f"{o['held_fraction']:.0%} of seeds",
            file=sys.stderr,
        )
    print(
        json.dumps(
            {
                "budget": BUDGET,
                "tail_epochs": TAIL,
                "seeds": args.seeds,
                "modes": out,
                "machine": machine(),
                "date": today(),
            }
        )
    )


if __name__ == "__main__":
    main()
