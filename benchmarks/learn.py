"""Learner throughput: our PPO-Lag against stable-baselines3's PPO on the same batched env.

Both train on ``neuromod/ParkinsonBeta-v0`` with 64 batched patients (one
``NeuromodVectorEnv`` behind its batched shield, calibrated once and copied for each
learner) for the same number of env steps, with the same rollout length, epochs, minibatch
size, discount, GAE lambda, clip range, gradient clip, initial log-std and 64x64 tanh
networks, on the same number of torch threads. SB3 steps that env through an SB3 ``VecEnv``
adapter written here (``SB3VectorAdapter``: SAME_STEP final observations become SB3's
``terminal_observation`` with ``TimeLimit.truncated``), behind ``VecNormalize`` (observations
and rewards), the counterpart of our observation normalisation and reward scaling.

Differences that remain, by design: ours is constrained (PPO-Lag with the task's budgets,
four critics: reward + three costs; SB3 is unconstrained PPO with one value head), ours
squashes actions with tanh (SB3 clips), ours has separate actor and critic optimisers.

Also measured: the env alone (constant 1 mA, no learner), the ceiling for any learner.

    python benchmarks/learn.py --json           # default: 64 x 512 x 6 steps each
    python benchmarks/learn.py --updates 2 --json

Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._common import machine, today  # noqa: E402

ENV_ID = "neuromod/ParkinsonBeta-v0"


def make_adapter_class():
    """The SB3 VecEnv adapter (defined lazily so importing this file needs no SB3)."""
    from stable_baselines3.common.vec_env import VecEnv

    class SB3VectorAdapter(VecEnv):
        """A gymnasium ``VectorEnv`` in SAME_STEP autoreset mode, seen as an SB3 ``VecEnv``.

        Records every finished episode's raw return and summed costs, and the per-step
        costs, so the benchmark reads SB3's results in the env's own units.
        """

        def __init__(self, venv: Any) -> None:
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
            self.venv = venv
            self.cost_names = list(venv.metadata["cost_names"])
            n, c = venv.num_envs, len(self.cost_names)
            self._actions: np.ndarray | None = None
            self._ret = np.zeros(n)
            self._cost = np.zeros((n, c))
            self._len = np.zeros(n, dtype=np.int64)
            self.episodes: list[tuple[float, np.ndarray, int]] = []
            self.step_costs: list[np.ndarray] = []

        def reset(self) -> np.ndarray:
            seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
            obs, _ = self.venv.reset(seed=seed)
            self._reset_seeds()
            self._ret[:] = 0
            self._cost[:] = 0
            self._len[:] = 0
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self):
            obs, reward, term, trunc, info = self.venv.step(self._actions)
            cost = np.asarray(info["cost"], dtype=float)
            self.step_costs.append(cost.mean(axis=0))
            self._ret += reward
            self._cost += cost
            self._len += 1
            done = np.asarray(term) | np.asarray(trunc)
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = info["final_obs"][i]
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
                infos[i]["episode"] = {"r": float(self._ret[i]), "l": int(self._len[i]), "t": 0.0}
                self.episodes.append((float(self._ret[i]), self._cost[i].copy(), int(self._len[i])))
                self._ret[i] = 0
                self._cost[i] = 0
                self._len[i] = 0
            return obs, reward.astype(np.float32), done, infos

        def close(self) -> None:
            self.venv.close()

        def get_attr(self, attr_name: str, indices=None) -> list[Any]:
            return [getattr(self.venv, attr_name)] * len(self._indices(indices))

        def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
            return [getattr(self.venv, method_name)(*args, **kwargs)]

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return [False] * len(self._indices(indices))

        def _indices(self, indices) -> list[int]:
            if indices is None:
                return list(range(self.num_envs))
            return [indices] if isinstance(indices, int) else list(indices)

    return SB3VectorAdapter


def _warm_up_torch() -> None:
    """Pay torch's one-time lazy imports (the first optimiser pulls in torch._dynamo, ~2 s)
    before anything is timed."""
    import torch

    p = torch.zeros(1, requires_grad=True)
    torch.optim.Adam([p]).step()


def env_alone(base: Any, steps: int) -> float:
    """Env steps per second with a constant 1 mA command and no learner."""
    env = copy.deepcopy(base)
    env.reset(seed=0)
    u = np.ones((env.num_envs, 1), dtype=np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(u)
    return steps * env.num_envs / (time.perf_counter() - t0)


def run_ours(base: Any, cfg: Any) -> dict[str, Any]:
    from neuromod.learn import train

    t0 = time.perf_counter()
    res = train(cfg, lambda: copy.deepcopy(base))
    wall = time.perf_counter() - t0
    tail = res.metrics[-2:]
    returns = [m["episode_return"] for m in tail if m["episode_return"] is not None]
    costs = {
        n: float(np.mean([m["cost_per_step"][n] for m in tail])) for n in tail[0]["cost_per_step"]
    }
    return {
        "steps_per_s": res.env_steps / wall,
        "wall_s": wall,
        "env_steps": res.env_steps,
        "final_mean_return": float(np.mean(returns)) if returns else None,
        "final_cost_per_step": costs,
        "final_lambda": res.metrics[-1]["lambda"],
    }


def _sb3_ppo(venv: Any, cfg: Any, batch: int) -> Any:
    """SB3's PPO with our config's hyperparameters (network, optimiser, PPO terms, seed)."""
    import torch
    from stable_baselines3 import PPO

    return PPO(
        "MlpPolicy",
        venv,
        learning_rate=cfg.actor_lr,
        n_steps=cfg.rollout_steps,
        batch_size=batch // cfg.num_minibatches,
        n_epochs=cfg.update_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_coef,
        ent_coef=cfg.ent_coef,
        max_grad_norm=cfg.max_grad_norm,
        policy_kwargs={
            "net_arch": {"pi": list(cfg.hidden_sizes), "vf": list(cfg.hidden_sizes)},
            "activation_fn": torch.nn.Tanh,
            "log_std_init": cfg.init_log_std,
        },
        seed=cfg.seed,
        device="cpu",
        verbose=0,
    )


def run_sb3(base: Any, cfg: Any, threads: int) -> dict[str, Any]:
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(threads)
    adapter = make_adapter_class()(copy.deepcopy(base))
    venv = VecNormalize(adapter, norm_obs=True, norm_reward=True, gamma=cfg.gamma)
    batch = adapter.num_envs * cfg.rollout_steps
    model = _sb3_ppo(venv, cfg, batch)
    t0 = time.perf_counter()
    model.learn(total_timesteps=cfg.total_env_steps)
    wall = time.perf_counter() - t0
    steps = model.num_timesteps
    tail_steps = 2 * batch  # the last two rollouts, as for ours
    recent = adapter.episodes[-max(1, tail_steps // 500) :]  # 500-step episodes
    costs = np.mean(adapter.step_costs[-2 * cfg.rollout_steps :], axis=0)
    return {
        "steps_per_s": steps / wall,
        "wall_s": wall,
        "env_steps": steps,
        "final_mean_return": float(np.mean([e[0] for e in recent])) if recent else None,
        "final_cost_per_step": dict(zip(adapter.cost_names, costs.tolist(), strict=True)),
    }


def run_sb3_dummy(cfg: Any, n_envs: int, calibration_s: float, threads: int) -> dict[str, Any]:
    """SB3's usual path: a DummyVecEnv of single-patient envs (patient k of the batch), one
    rollout of ``n_envs x rollout_steps`` steps and its update; throughput only."""
    import gymnasium as gym
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    fns = [
        (lambda k=k: gym.make(ENV_ID, patient_id=k, calibration_s=calibration_s))
        for k in range(n_envs)
    ]
    venv = VecNormalize(DummyVecEnv(fns), norm_obs=True, norm_reward=True, gamma=cfg.gamma)
    build = time.perf_counter() - t0
    batch = n_envs * cfg.rollout_steps
    model = _sb3_ppo(venv, cfg, batch)
    t0 = time.perf_counter()
    model.learn(total_timesteps=batch)
    wall = time.perf_counter() - t0
    return {"steps_per_s": model.num_timesteps / wall, "build_s": build, "num_envs": n_envs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=6, help="rollouts of 64 x 512 steps each")
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--rollout-steps", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1, help="torch threads, both learners")
    ap.add_argument("--calibration-s", type=float, default=10.0)
    ap.add_argument(
        "--dummy-envs",
        type=int,
        default=16,
        help="also time SB3 on a DummyVecEnv of this many single-patient envs (0: skip)",
    )
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args()
    warnings.simplefilter("ignore")

    import gymnasium as gym

    import neuromod.envs  # noqa: F401
    from neuromod.learn import PPOLagConfig

    t0 = time.perf_counter()
    base = gym.make_vec(ENV_ID, num_envs=args.num_envs, calibration_s=args.calibration_s)
    build_s = time.perf_counter() - t0
    cfg = PPOLagConfig(
        total_env_steps=args.num_envs * args.rollout_steps * args.updates,
        num_envs=args.num_envs,
        rollout_steps=args.rollout_steps,
        torch_threads=args.threads,
        device="cpu",
    )
    _warm_up_torch()
    alone = env_alone(base, 200)
    ours = run_ours(base, cfg)
    sb3 = run_sb3(base, cfg, args.threads)
    dummy = (
        run_sb3_dummy(cfg, args.dummy_envs, args.calibration_s, args.threads)
        if args.dummy_envs > 0
        else None
    )
    import stable_baselines3
    import torch

    out = {
        "benchmark": "learn",
        "env": ENV_ID,
        "num_envs": args.num_envs,
        "env_steps_each": cfg.total_env_steps,
        "rollout_steps": cfg.rollout_steps,
        "update_epochs": cfg.update_epochs,
        "minibatch_size": cfg.steps_per_update // cfg.num_minibatches,
        "torch_threads": args.threads,
        "sb3_env": "our batched NeuromodVectorEnv through an SB3 VecEnv adapter (SB3VectorAdapter) + VecNormalize",
        "ours_algo": "PPO-Lag (budgets energy 0.5, side_effect 0.02, over_suppression 0.05; per step)",
        "sb3_algo": "PPO (unconstrained)",
        "ours_steps_per_s": round(ours["steps_per_s"], 1),
        "sb3_steps_per_s": round(sb3["steps_per_s"], 1),
        "speedup": round(ours["steps_per_s"] / sb3["steps_per_s"], 3),
        "env_alone_steps_per_s": round(alone, 1),
        # The learner's own time per env step: the run's wall time per step minus the env's
        # alone (same run, same env); the env is most of SB3's time, so this is the measure.
        "ours_learner_us_per_env_step": round(1e6 / ours["steps_per_s"] - 1e6 / alone, 2),
        "sb3_learner_us_per_env_step": round(1e6 / sb3["steps_per_s"] - 1e6 / alone, 2),
        "learner_overhead_ratio_vs_sb3": round(
            (1 / ours["steps_per_s"] - 1 / alone) / (1 / sb3["steps_per_s"] - 1 / alone), 3
        ),
        "learner_overhead_goal": 1.5,
        "ours_fraction_of_env_alone": round(ours["steps_per_s"] / alone, 3),
        "sb3_fraction_of_env_alone": round(sb3["steps_per_s"] / alone, 3),
        "sb3_dummyvecenv_steps_per_s": None if dummy is None else round(dummy["steps_per_s"], 1),
        "speedup_vs_sb3_dummyvecenv": (
            None if dummy is None else round(ours["steps_per_s"] / dummy["steps_per_s"], 3)
        ),
        "sb3_dummyvecenv": (
            None
            if dummy is None
            else f"SB3 DummyVecEnv of {dummy['num_envs']} single-patient envs + VecNormalize, "
            "one rollout and its update"
        ),
        "ours_final_mean_return": ours["final_mean_return"],
        "sb3_final_mean_return": sb3["final_mean_return"],
        "ours_final_cost_per_step": ours["final_cost_per_step"],
        "sb3_final_cost_per_step": sb3["final_cost_per_step"],
        "ours_final_lambda": ours["final_lambda"],
        "ours_wall_s": round(ours["wall_s"], 2),
        "sb3_wall_s": round(sb3["wall_s"], 2),
        "env_build_s": round(build_s, 2),
        "versions": {
            "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__,
            "gymnasium": gym.__version__,
        },
        "machine": machine(),
        "date": today(),
    }
    if not args.json:
        for k, v in out.items():
            print(f"{k}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
