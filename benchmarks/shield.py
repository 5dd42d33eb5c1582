"""Shield latency and correctness: the closed-form projection against the cvxpy reference.

    python benchmarks/shield.py --json

Runs 10^5 proposals (a third each at 1, 4 and 8 channels; about 10 % NaN or infinite, 5 %
at +-1e300, the rest spread well beyond the window) through `Shield.project` for one
patient at a time, as a control loop would, with each output fed back as the next previous
command. The cvxpy reference (the same pipeline with `method="cvxpy"`, ~1 ms a solve) runs on
a random subsample of the same inputs. Every output of both paths is audited by
`safety.audit.count_violations`, independently of the shield's own bounds.

Then the guarantee where it counts, at the patient's input: `LinearBiomarker-v0` with 3
channels under a 2.9 mA cap (16 patients, 10^5 patient-steps per dtype by default), driven
with wild proposals through the real `VectorShieldWrapper`, with the patient model's own
`step` recorded. Each dtype's row audits what the patient received (ramps from what it
received the period before) beside the shield's own float64 outputs (ramps from the shield's
previous command); the baseline is the wrapper as it was before (round to the nearest
float32, ramps from the float64 command), in the same run. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402
from safety import Shield, StimulationLimits, VectorShieldWrapper  # noqa: E402
from safety.audit import count_violations  # noqa: E402


def proposals(rng: np.random.Generator, n: int, c: int) -> np.ndarray:
    """Random proposals with NaN, infinities, huge and out-of-range values among them."""
    p = rng.uniform(-2.0, 6.0, (n, c))
    kind = rng.random(n)
    p[kind < 0.05] = np.nan
    inf_rows = (kind >= 0.05) & (kind < 0.10)
    p[inf_rows] = rng.choice([np.inf, -np.inf], size=(int(inf_rows.sum()), c))
    huge = (kind >= 0.10) & (kind < 0.15)
    p[huge] = rng.choice([1e300, -1e300], size=(int(huge.sum()), c))
    # Mix single bad channels into otherwise fine rows, too.
    one = (kind >= 0.15) & (kind < 0.18)
    p[one, 0] = np.nan
    return p


def run(n_total: int, n_ref: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    dt_s = 0.02
    lat, ref_lat = [], []
    max_diff = 0.0
    violations = 0
    n_ref_feasible = 0
    per_c = {}
    for c in (1, 4, 8):
        lim = StimulationLimits(
            n_channels=c,
            amplitude_ma=(0.0, 3.0),
            total_current_ma=1.5 * c if c > 1 else None,
            ramp_up_ma_per_s=5.0,
            ramp_down_ma_per_s=10.0,
        )
        fast = Shield(lim, dt_s)
        ref = Shield(lim, dt_s, method="cvxpy")
        n = n_total // 3
        props = proposals(rng, n, c)
        prevs = np.empty((n, c))
        outs = np.empty((n, c))
        prev = np.zeros((1, c))
        times = np.empty(n)
        for i in range(n):
            p = props[i : i + 1]
            t0 = time.perf_counter_ns()
            u, _ = fast.project(p, prev)
            times[i] = time.perf_counter_ns() - t0
            prevs[i], outs[i] = prev[0], u[0]
            prev = u
        violations += count_violations(lim, dt_s, prevs, outs)["total"]
        lat.append(times)
        idx = rng.choice(n, size=min(n_ref, n), replace=False)
        rtimes = np.empty(len(idx))
        routs = np.empty((len(idx), c))
        for j, i in enumerate(idx):
            t0 = time.perf_counter_ns()
            u, rec = ref.project(props[i : i + 1], prevs[i : i + 1])
            rtimes[j] = time.perf_counter_ns() - t0
            routs[j] = u[0]
            # Compare where the reference solved a well-scaled instance: at +-1e300 cvxpy's
            # solvers report "optimal" for in-bounds but wrong answers (the shield still
            # bounds them; only the closed form is exact there).
            if rec.fallback[0] == 0 and np.all(np.abs(props[i]) <= 1e3):
                n_ref_feasible += 1
                max_diff = max(max_diff, float(np.max(np.abs(u[0] - outs[i]))))
        violations += count_violations(lim, dt_s, prevs[idx], routs)["total"]
        ref_lat.append(rtimes)
        per_c[c] = {
            "shield_p50_us": float(np.percentile(times, 50) / 1e3),
            "shield_p99_us": float(np.percentile(times, 99) / 1e3),
            "cvxpy_p50_us": float(np.percentile(rtimes, 50) / 1e3),
        }
    lat_all = np.concatenate(lat) / 1e3
    ref_all = np.concatenate(ref_lat) / 1e3
    p50, ref50 = float(np.percentile(lat_all, 50)), float(np.percentile(ref_all, 50))
    return {
        "shield_p50_us": round(p50, 2),
        "shield_p99_us": round(float(np.percentile(lat_all, 99)), 2),
        "cvxpy_p50_us": round(ref50, 2),
        "speedup": round(ref50 / p50, 1),
        "max_abs_diff_ma": max_diff,
        "violations": int(violations),
        "n_proposals": int(len(lat_all)),
        "n_reference": int(len(ref_all)),
        "n_reference_compared": int(n_ref_feasible),
        "per_channels": {
            str(k): {kk: round(vv, 2) for kk, vv in v.items()} for k, v in per_c.items()
        },
        "machine": machine(),
        "date": today(),
    }


class _NearestCastWrapper(VectorShieldWrapper):
    """The wrapper as it was before issue 16 (the baseline): the shield's float64 command
    rounded to the nearest value of the env's dtype, ramps measured from the float64
    command, not from what the patient received."""

    def step(self, actions):
        applied, _ = self.shield.project(np.asarray(actions, float), self.previous_ma)
        self.previous_ma = applied
        return self.env.step(applied.astype(self.env.single_action_space.dtype))


def patient_side(n_steps: int, seed: int, n_envs: int = 16) -> dict:
    """What the patient model receives, audited, per action dtype and for the baseline."""
    import gymnasium as gym

    import neuromod.envs  # noqa: F401  (registers the tasks)

    limits = {"n_channels": 3, "amplitude_ma": (0.0, 3.0), "total_current_ma": 2.9}
    out = {}
    for label, dtype, cls in (
        ("float32", "float32", None),
        ("float64", "float64", None),
        ("float32_nearest_cast_baseline", "float32", _NearestCastWrapper),
    ):
        env = gym.make_vec(
            "neuromod/LinearBiomarker-v0",
            num_envs=n_envs,
            vectorization_mode="vector_entry_point",
            limits=limits,
            calibration_s=8.0,
            episode_s=1e9,
            action_dtype=dtype,
        )
        if cls is not None:
            env = cls(env.env, env.shield)
        base, shield = env.unwrapped, env.shield
        lim, dt = base.loop.limits, base.dt
        got: list[np.ndarray] = []
        shield_io: list[tuple[np.ndarray, np.ndarray]] = []
        real_step, real_project = base.loop.patients.step, shield.project

        def step(u, *a, _real=real_step, _got=got, **k):
            _got.append(np.array(u, dtype=np.float64))
            return _real(u, *a, **k)

        def project(p, prev, _real=real_project, _io=shield_io):
            u, rec = _real(p, prev)
            _io.append((np.array(prev, float), u.copy()))
            return u, rec

        base.loop.patients.step = step
        shield.project = project  # records the shield's own input and output
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        steps = max(1, n_steps // n_envs)
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(proposals(rng, n_envs, 3))
        wall = time.perf_counter() - t0
        initial = np.tile(np.asarray(lim.safe_default, float), (n_envs, 1))
        received = np.concatenate(got)
        prev = np.concatenate([initial, received[:-n_envs]])
        at_patient = count_violations(lim, dt, prev, received)
        s_prev = np.concatenate([p for p, _ in shield_io])
        s_out = np.concatenate([u for _, u in shield_io])
        at_shield = count_violations(lim, dt, s_prev, s_out)
        out[label] = {
            "patient_steps": int(len(received)),
            "violations_at_patient": {k: int(v) for k, v in at_patient.items() if v},
            "violations_at_patient_total": int(at_patient["total"]),
            "violations_at_shield_total": int(at_shield["total"]),
            "wrapper_step_us": round(1e6 * wall / steps, 1),
        }
        env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--json", action="store_true", help="print the JSON summary last (always printed)"
    )
    ap.add_argument("--n", type=int, default=100_000, help="proposals through the fast path")
    ap.add_argument("--n-ref", type=int, default=1000, help="reference solves per channel count")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--patient-steps", type=int, default=100_000, help="patient-steps per dtype (0: skip)"
    )
    args = ap.parse_args()
    res = run(args.n, args.n_ref, args.seed)
    if args.patient_steps:
        res["at_the_patient"] = patient_side(args.patient_steps, args.seed)
        for k, v in res["at_the_patient"].items():
            print(
                f"{k}: {v['patient_steps']} patient-steps, violations at the patient "
                f"{v['violations_at_patient_total']} {v['violations_at_patient']}, at the "
                f"shield {v['violations_at_shield_total']}"
            )
    for c, v in res["per_channels"].items():
        print(
            f"{c} channel(s): shield p50 {v['shield_p50_us']} us, p99 {v['shield_p99_us']} us; cvxpy p50 {v['cvxpy_p50_us']} us"
        )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
