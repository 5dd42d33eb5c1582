"""Evaluation on walker tasks: the learned policy on walker copies, episodes to their own end."""

from __future__ import annotations

from typing import Any

import numpy as np

from neuromod.controllers import Controller
from neuromod.runner.audit import _box_violations
from neuromod.runner.base import Progress
from neuromod.runner.build import env_kwargs
from neuromod.runner.metrics import Accumulator, Evaluation
from neuromod.scenario import Scenario
from neuromod.stats import _add_budgets, mean_ci95


class WalkerEvaluator:
    """Runs the learned policy on walker copies: episodes to their own end (fall or limit)."""

    def __init__(self, s: Scenario, recorder: Any, progress: Progress) -> None:
        self.s, self.recorder, self.progress = s, recorder, progress
        self.cost_names = ["velocity"]

    def evaluate(
        self, label: str, ctrl: Controller, lambdas: dict[str, float] | None = None
    ) -> Evaluation:
        import gymnasium as gym

        import neuromod.envs  # noqa: F401

        s = self.s
        n = s.patients.held_out
        kw = env_kwargs(s, "eval")
        episodes = s.evaluation.episodes
        returns = np.zeros((n, episodes))
        costs = np.zeros((n, episodes))
        lengths = np.zeros((n, episodes))
        interventions = np.zeros(n)
        violations = np.zeros(n)
        key = f"eval:{label}"
        self.progress.start(key, f"evaluate {label}", n * episodes, "episodes")
        ep_values = []
        for i in range(n):
            env = gym.make(s.env_id, **kw)
            shield = _find_shield(env)
            for ep in range(episodes):
                obs, _ = env.reset(seed=s.held_out_seed + 1000 * i + ep)
                ctrl.reset(1)
                prev = np.asarray(shield.limits.safe_default, float) if shield else None
                done = False
                while not done:
                    a = np.asarray(ctrl.act(np.asarray(obs, np.float32)[None]), float).reshape(-1)
                    obs, r, term, trunc, info = env.step(a.astype(np.float32))
                    done = term or trunc
                    returns[i, ep] += float(r)
                    costs[i, ep] += float(np.sum(info.get("cost", 0.0)))
                    lengths[i, ep] += 1
                    sh = info.get("shield")
                    if sh is not None:
                        interventions[i] += bool(sh["intervened"])
                        applied = np.asarray(sh["applied"], float)
                        violations[i] += _box_violations(shield, prev, applied)
                        prev = applied
                summary = {
                    "return": float(returns[i, ep]),
                    "velocity": float(costs[i, ep]),
                    "length": int(lengths[i, ep]),
                }
                ep_values.append({"patient": i, "episode": ep, **summary})
                self.recorder.log_episode(label, i, ep, summary)
                self.progress.advance(key, 1)
            env.close()
        self.progress.finish(key)
        acc = Accumulator(n, 1)
        acc.steps = int(lengths.sum())
        ev = Evaluation(label, acc, {}, ep_values)
        ev.extra = {
            "returns": returns,
            "costs": costs,
            "lengths": lengths,
            "interventions": interventions,
            "violations": violations,
        }
        return ev

    def metrics(self, ev: Evaluation, budgets: dict[str, float]) -> dict[str, Any]:
        w = ev.extra
        m = {
            "episode_return": mean_ci95(w["returns"].mean(axis=1)),
            "velocity": mean_ci95(w["costs"].mean(axis=1)),
            "episode_length": mean_ci95(w["lengths"].mean(axis=1)),
            "shield_interventions": {
                **mean_ci95(w["interventions"]),
                "total": int(w["interventions"].sum()),
            },
            "hard_limit_violations": {
                **mean_ci95(w["violations"]),
                "total": int(w["violations"].sum()),
            },
        }
        m["n_patients"] = self.s.patients.held_out
        _add_budgets(m, budgets)
        m["params"] = ev.params
        return m


def _find_shield(env: Any) -> Any:
    e = env
    while e is not None:
        if hasattr(e, "shield"):
            return e.shield
        e = getattr(e, "env", None)
    return None
