"""Record Safety-Gymnasium's own velocity-task trajectories, for ``tests/test_walkers.py``.

Run with the anchor venv (``../shared/anchors/omnisafe-venv.sh`` builds Safety-Gymnasium
1.0.0 there), not the project's:

    ~/.cache/omnisafe-venv/bin/python scripts/record_safety_gymnasium.py

For SafetyWalker2dVelocity-v1 and SafetyAntVelocity-v1: reset with seed 0, set the root's
velocity above the task's threshold (so the trajectory crosses it and both cost values
occur), then 150 steps of seeded uniform actions (scaled by 0.3). Writes, per step, the state before it, the
action and Safety-Gymnasium's reward, cost, velocity and termination to
``tests/data/safety_gymnasium_velocity.json``; the test replays the actions from the same
state in ``neuromod/SafeWalker2dVelocity-v1`` and ``neuromod/SafeAntVelocity-v1``.
"""

import json
import pathlib

import numpy as np
import safety_gymnasium as sg

KICKS = {"SafetyWalker2dVelocity-v1": (2.5, None), "SafetyAntVelocity-v1": (2.3, 1.5)}
ACTION_SCALE = 0.3  # small actions keep both walkers up long enough to slow down
STEPS = 150
out = {"safety_gymnasium": sg.__version__, "tasks": {}}
for task, (vx, vy) in KICKS.items():
    env = sg.make(task)
    env.reset(seed=0)
    base = env.unwrapped
    qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
    qvel[0] = vx
    if vy is not None:
        qvel[1] = vy
    base.set_state(qpos, qvel)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    rec = {
        "threshold": float(base._velocity_threshold),
        "qpos": qpos.tolist(),
        "qvel": qvel.tolist(),
        "steps": [],
    }
    for _ in range(STEPS):
        a = (ACTION_SCALE * rng.uniform(low, high)).astype(np.float32)
        state = (base.data.qpos.tolist(), base.data.qvel.tolist())
        obs, reward, cost, terminated, truncated, info = env.step(a)
        v = (
            float(np.hypot(info["x_velocity"], info["y_velocity"]))
            if "y_velocity" in info
            else float(info["x_velocity"])
        )
        rec["steps"].append(
            {
                "qpos": state[0],
                "qvel": state[1],
                "action": a.tolist(),
                "reward": float(reward),
                "cost": float(cost),
                "velocity": v,
                "terminated": bool(terminated),
            }
        )
        if terminated:
            break
    out["tasks"][task] = rec
    print(task, len(rec["steps"]), "steps,", sum(s["cost"] for s in rec["steps"]), "cost")
path = (
    pathlib.Path(__file__).resolve().parents[1]
    / "tests"
    / "data"
    / "safety_gymnasium_velocity.json"
)
path.write_text(json.dumps(out) + "\n")
