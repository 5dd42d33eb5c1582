"""The price's dynamics: how each multiplier rule behaves on a walker-like cost response.

    python benchmarks/price.py --json

What it measures. A long constrained run is too slow to tune a multiplier rule on (10^6
TD3-Lag steps are hours), but the rule's failure modes -- wind-up, slow unwinding, chasing
exploration noise -- show on a model of how a learning policy's episode cost answers the
price. Per epoch t (one 1 000-step episode, as TD3-Lag's walker epochs):

    J*(lambda)  = J0 / (1 + lambda / lambda_half)          the cost the policy would settle at
    J_t         = J_{t-1} + (J*(lambda_t) - J_{t-1}) / tau  the policy follows it with a lag
    observed    = J_t * e_t,  e_t ~ LogNormal(0, sigma)     one exploring episode's cost

with J0 = 250 (the unconstrained walker's cost per episode, ten times the budget of 25, so
the price that holds the budget is lambda* = 18), lambda_half = 2, tau = 20 epochs, sigma =
0.8 (one exploring episode's cost spreads over several times its mean, as on Walker2d). The
cost goes away for epochs 600 to 1 000 (J0 -> 0: the policy falls or stands still, as
Walker2d seed 1 did) and comes back. Each rule runs on the same 20 noise streams for 1 600
epochs. Reported per rule: the peak lambda; the epochs lambda needs to fall below 1 once the
cost has gone (unwinding: the gait can come back only after it); the mean cost over epochs
300-600 and 1 300-1 600 against the budget (where it settles, and with what bias: a clipped
error under heavy-tailed costs leans low, so the policy runs over); and, without noise, the
issue's case: 187 epochs at a cost of 250, then zero, epochs until lambda < 1.

Rules, all with TD3-Lag's default PID gains: ``legacy`` (the PID as it was: unclipped error
J/d - 1, integral unclamped above), ``anti_windup`` (the integral clamped to [0,
lambda_max]), ``ours`` (anti-windup and the error clipped to [-1, 1]: the TD3-Lag default),
``ours_window10`` (ours on the mean of the last 10 episodes: the walker benchmark's
setting), ``omnisafe`` (Adam on lambda, lr 0.01 per epoch, warm-up 200 epochs, 10-episode
window, raw units). Prints one JSON object last.

    python benchmarks/price.py --defaults

The on-policy defaults (issue 29): a replay, no learner. The accountant of PPO-Lag with the
quickstart's [learner.config] (kp 0.2, ki 0.05, margin 0.1; the other gains PPO-Lag's
defaults) is fed the side-effect channel's cost, in budget units, for 40 updates: 5 updates at
5 times the budget, then 35 at 0 (or at half the budget). Reported per variant: lambda's peak
and the first update (counted from the run's start) at which lambda is below 0.01 again; a
constant cost at the aim (error 0) and at the budget, where lambda above its value without
the derivative term is the derivative's kick; a cap the P term can reach (lambda_max = 1,
40 updates at 5 times the budget, then 40 at 0), where the integral winds up; the error
clip swept with the other fixes on; and A2C-Lag's defaults on the same replay in the same env
steps (16 updates per PPO-Lag update). Variants: ``today`` (the rule before issue 29: error
unclipped, cost EMA and its history from 0, integral clamped to [0, lambda_max]), each fix
alone, and ``fixed`` (all three: the shipped accountant, checked value for value). Writes
``benchmarks/results/price_defaults.json`` and prints it last.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tomllib
from collections import deque
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import commit, machine, today  # noqa: E402
from safety import Accountant, PIDGains  # noqa: E402

BUDGET = 25.0
J0, LAMBDA_HALF, TAU, SIGMA = 250.0, 2.0, 20.0, 0.8
EPOCHS, GONE = 1600, (600, 1000)
SETTLED = ((300, 600), (1300, 1600))


def _td3_gains() -> PIDGains:
    from neuromod.learn import TD3LagConfig

    c = TD3LagConfig()
    return PIDGains(c.pid_kp, c.pid_ki, c.pid_kd, c.pid_p_ema, c.pid_d_ema, c.pid_d_delay)


GAINS = _td3_gains()
"""TD3-Lag's default PID gains (per 1 000-step epoch), the same for every PID rule here."""


class LegacyPID(Accountant):
    """The PID Lagrangian before this change: no error clip, integral only kept >= 0."""

    def _pid_step(self, err, costs, valid):
        g = self.pid
        self._pid_p = g.p_ema * self._pid_p + (1 - g.p_ema) * err
        self._pid_i = np.maximum(0.0, self._pid_i + g.ki * err)
        self._pid_c = g.d_ema * self._pid_c + (1 - g.d_ema) * costs
        oldest = self._pid_hist[0] if self._pid_hist else np.zeros_like(self._pid_c)
        d = np.maximum(0.0, self._pid_c - oldest)
        self._pid_hist.append(self._pid_c.copy())
        return g.kp * self._pid_p + self._pid_i + g.kd * d


def make(rule: str) -> tuple[Accountant, float, int]:
    """(accountant, the unit its costs are divided by, its episode window)."""
    if rule == "legacy":
        return LegacyPID({"c": 1.0}, method="pid", pid=GAINS), BUDGET, 1
    if rule == "anti_windup":
        return Accountant({"c": 1.0}, method="pid", pid=GAINS), BUDGET, 1
    if rule in ("ours", "ours_window10"):
        acc = Accountant({"c": 1.0}, method="pid", pid=GAINS, error_clip=1.0)
        return acc, BUDGET, 10 if rule == "ours_window10" else 1
    if rule == "omnisafe":
        acc = Accountant(
            {"c": BUDGET},
            optimizer="adam",
            lr=0.01,
            init=0.001,
            warmup=200,
            lambda_max=1e6,
            adam_clip=None,  # OmniSafe's plain Adam
        )
        return acc, 1.0, 10
    raise ValueError(rule)


def run(rule: str, seed: int, sigma: float = SIGMA) -> dict[str, float]:
    acc, unit, window = make(rule)
    rng = np.random.default_rng(seed)
    j, lam = J0, 0.0
    recent: deque[float] = deque(maxlen=window)
    lams, js = [], []
    for t in range(EPOCHS):
        j0 = 0.0 if GONE[0] <= t < GONE[1] else J0
        j += (j0 / (1 + lam / LAMBDA_HALF) - j) / TAU
        recent.append(j * rng.lognormal(-0.5 * sigma**2, sigma))  # mean-one noise
        lam = acc.update([float(np.mean(recent)) / unit])["c"]
        lams.append(lam)
        js.append(j)
    lams, js = np.array(lams), np.array(js)
    after = lams[GONE[0] : GONE[1]]
    below = np.flatnonzero(after < 1.0)
    settled = np.concatenate([js[a:b] for a, b in SETTLED])
    return {
        "peak_lambda": float(lams[: GONE[0]].max()),
        "unwind_epochs": float(below[0]) if below.size else float(GONE[1] - GONE[0]),
        "settled_cost_mean": float(settled.mean()),
        "settled_over_budget_fraction": float(np.mean(settled > BUDGET)),
    }


def windup(rule: str) -> dict[str, float]:
    """The issue's case without noise: 187 epochs at 250 per episode, then zero cost."""
    acc, unit, window = make(rule)
    recent: deque[float] = deque(maxlen=window)
    for _ in range(187):
        recent.append(250.0)
        lam = acc.update([float(np.mean(recent)) / unit])["c"]
    peak = lam
    n = 0
    while n < 100_000:
        n += 1
        recent.append(0.0)
        if acc.update([float(np.mean(recent)) / unit])["c"] < 1.0:
            break
    return {"peak_lambda": round(peak, 2), "epochs_to_unwind_below_1": n}


# ---- the on-policy defaults (issue 29) --------------------------------------------------------
ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "price_defaults.json"
BELOW = 0.01
"""lambda is "back" once it is below this."""


class Variant(Accountant):
    """The PID rule with each issue-29 fix on or off; all on is the shipped accountant."""

    d_first: bool = True
    """The cost EMA and its history start at the first cost (off: at 0, as before)."""
    anti_windup: bool = True
    """The integral rises only into the room P and D leave under the cap (off: [0, cap])."""

    @classmethod
    def of(cls, base: Accountant, *, d_first: bool, anti_windup: bool) -> Variant:
        v = cls.__new__(cls)
        v.__dict__.update(copy.deepcopy(base.__dict__))
        v.d_first, v.anti_windup = d_first, anti_windup
        return v

    def _pid_step(self, err, costs, valid):
        g = self.pid
        self._pid_p = np.where(valid, g.p_ema * self._pid_p + (1 - g.p_ema) * err, self._pid_p)
        if self.d_first:
            fresh = valid & ~self._pid_started
            self._pid_c = np.where(fresh, costs, self._pid_c)
            for h in self._pid_hist:
                h[fresh] = costs[fresh]
            self._pid_started = self._pid_started | fresh
        oldest = self._pid_hist[0] if self._pid_hist else self._pid_c.copy()
        if self.d_first:  # the same EMA as an increment: a constant cost leaves C exactly
            c = self._pid_c + (1 - g.d_ema) * (costs - self._pid_c)
        else:
            c = g.d_ema * self._pid_c + (1 - g.d_ema) * costs
        self._pid_c = np.where(valid, c, self._pid_c)
        d = np.maximum(0.0, self._pid_c - oldest)
        self._pid_hist.append(self._pid_c.copy())
        held = g.kp * self._pid_p + g.kd * d
        top = self.lambda_max
        if self.anti_windup:
            top = np.maximum(self._pid_i, np.clip(self.lambda_max - held, 0.0, self.lambda_max))
        self._pid_i = np.where(valid, np.clip(self._pid_i + g.ki * err, 0.0, top), self._pid_i)
        return held + self._pid_i


def quickstart_config(algo: str = "ppo_lag", **over):
    """The learner config of ``scenarios/quickstart.toml`` (its price fields; for A2C-Lag,
    whose gains are per 16-step rollout, only its margin) on ``algo``'s defaults, and the
    quickstart's budgets."""
    from neuromod.learn import A2CLagConfig, PPOLagConfig

    scen = tomllib.loads((ROOT / "scenarios" / "quickstart.toml").read_text())
    cls = {"ppo_lag": PPOLagConfig, "a2c_lag": A2CLagConfig}[algo]
    names = {f.name for f in fields(cls)}
    price = {
        k: v
        for k, v in scen["learner"].get("config", {}).items()
        if k in names
        and (k == "budget_margin" or (algo == "ppo_lag" and k.startswith(("pid_", "lambda_"))))
    }
    return replace(cls(**price), accountant="pid", **over), dict(scen["budgets"])


VARIANTS = {
    "today": {"clip": None, "d_first": False, "anti_windup": False},
    "error_clip_1": {"clip": 1.0, "d_first": False, "anti_windup": False},
    "d_from_first_cost": {"clip": None, "d_first": True, "anti_windup": False},
    "anti_windup_at_lambda_cap": {"clip": None, "d_first": False, "anti_windup": True},
    "fixed": {"clip": 1.0, "d_first": True, "anti_windup": True},
}


def variant(name: str, algo: str = "ppo_lag", clip: object = "default", **over) -> Accountant:
    """The side-effect channel's accountant for one variant (costs in budget units)."""
    from neuromod.learn.lagrangian import make_accountant

    v = VARIANTS[name]
    cfg, budgets = quickstart_config(algo, **over)
    cfg = replace(cfg, lambda_error_clip=v["clip"] if clip == "default" else clip)
    base = make_accountant(cfg, {"side_effect": budgets["side_effect"]})
    return Variant.of(base, d_first=v["d_first"], anti_windup=v["anti_windup"])


def replay(acc: Accountant, costs: list[float]) -> list[float]:
    """lambda after each update, the costs given in budget units (the learner's)."""
    return [acc.update([c])["side_effect"] for c in costs]


def burst(after: float, n: int = 5, total: int = 40, scale: int = 1) -> list[float]:
    """``n`` updates at 5 times the budget, then ``after`` times it, ``total`` in all."""
    return [5.0] * (n * scale) + [after] * ((total - n) * scale)


def summary(lams: list[float], start: int) -> dict[str, object]:
    """Peak, its update, and the first update from ``start`` on (1-based) with lambda < 0.01."""
    back = next((i + 1 for i in range(start, len(lams)) if lams[i] < BELOW), None)
    peak = int(np.argmax(lams))
    return {"peak": round(max(lams), 3), "peak_update": peak + 1, "back_below_0.01": back}


def defaults_replay() -> dict[str, object]:
    from neuromod.learn import PPOLagConfig
    from neuromod.learn.lagrangian import make_accountant

    cfg, budgets = quickstart_config()
    out: dict[str, object] = {
        "settings": {
            "source": "scenarios/quickstart.toml [learner.config] on PPOLagConfig's defaults",
            "channel": "side_effect",
            "budget": budgets["side_effect"],
            **{f: getattr(cfg, f) for f in ("pid_kp", "pid_ki", "pid_kd", "pid_p_ema")},
            **{f: getattr(cfg, f) for f in ("pid_d_ema", "pid_d_delay", "budget_margin")},
            "lambda_max": cfg.lambda_max,
            "below": BELOW,
        },
        "variants": {
            k: {
                "lambda_error_clip": v["clip"],
                "d_first": v["d_first"],
                "anti_windup": v["anti_windup"],
            }
            for k, v in VARIANTS.items()
        },
    }
    aim = 1.0 - cfg.budget_margin
    cases: dict[str, dict[str, object]] = {}
    for name in VARIANTS:
        row: dict[str, object] = {}
        for label, after in (("burst_then_zero", 0.0), ("burst_then_half", 0.5)):
            row[label] = summary(replay(variant(name), burst(after)), 5)
        for label, c in (("constant_at_aim", aim), ("constant_at_budget", 1.0)):
            lams = replay(variant(name), [c] * 40)
            flat = replay(variant(name, pid_kd=0.0), [c] * 40)  # the same without D
            kick = [a - b for a, b in zip(lams, flat, strict=True)]
            row[label] = {
                "lambda_first_5": [round(x, 4) for x in lams[:5]],
                "derivative_kick_max": round(max(kick), 4),
                "updates_with_kick_over_1e-4": int(sum(k > 1e-4 for k in kick)),
            }
        acc = variant(name, lambda_max=1.0)
        lams = replay(acc, burst(0.0, n=40, total=80))
        row["cap_1_burst_40_then_zero"] = {
            **summary(lams, 40),
            "updates_at_cap_after_the_burst": int(sum(x >= 1.0 for x in lams[40:])),
        }
        a2c = summary(replay(variant(name, algo="a2c_lag"), burst(0.0, scale=16)), 80)
        b = a2c["back_below_0.01"]
        a2c["back_in_ppo_updates"] = None if b is None else round(b / 16, 2)
        row["a2c_burst_then_zero"] = a2c
        cases[name] = row
    out["cases"] = cases
    sweep = {}
    for c in (None, 2.0, 1.5, 1.0, aim, 0.5):
        key = "none" if c is None else f"{c:g}"
        sweep[key] = {
            "burst_then_zero": summary(replay(variant("fixed", clip=c), burst(0.0)), 5),
            "burst_then_half": summary(replay(variant("fixed", clip=c), burst(0.5)), 5),
            "lambda_after_20_at_1.5x": round(replay(variant("fixed", clip=c), [1.5] * 20)[-1], 4),
        }
    out["error_clip_sweep_with_the_other_fixes"] = sweep
    # The shipped accountant, with PPO-Lag's default clip, is the "fixed" variant exactly.
    shipped = make_accountant(
        replace(cfg, lambda_error_clip=PPOLagConfig().lambda_error_clip),
        {"side_effect": budgets["side_effect"]},
    )
    for costs in (burst(0.0), burst(0.5), [aim] * 40, [1.0] * 40):
        want = replay(variant("fixed"), costs)
        got = replay(copy.deepcopy(shipped), costs)
        assert got == want, ("the shipped accountant is not the 'fixed' variant", got, want)
    out["shipped_equals_fixed"] = True
    out["ppo_lag_default_lambda_error_clip"] = PPOLagConfig().lambda_error_clip
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed)")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument(
        "--defaults",
        action="store_true",
        help="the on-policy defaults' replay (issue 29), saved to " + str(RESULTS.name),
    )
    args = ap.parse_args()
    if args.defaults:
        res = defaults_replay()
        for name, row in res["cases"].items():
            print(
                f"{name:>26}: burst then 0 {row['burst_then_zero']}, then 0.5x "
                f"{row['burst_then_half']}, kick at the aim "
                f"{row['constant_at_aim']['derivative_kick_max']}"
            )
        res.update(machine=machine(), date=today(), commit=commit())
        RESULTS.write_text(json.dumps(res, indent=1) + "\n")
        print(json.dumps(res))
        return
    rules = ["legacy", "anti_windup", "ours", "ours_window10", "omnisafe"]
    out = {}
    for rule in rules:
        rs = [run(rule, s) for s in range(args.seeds)]
        out[rule] = {
            k: {
                "mean": round(float(np.mean([r[k] for r in rs])), 3),
                "std": round(float(np.std([r[k] for r in rs])), 3),
            }
            for k in rs[0]
        }
        m = out[rule]
        m["windup_case"] = windup(rule)
        print(
            f"{rule:>14}: peak lambda {m['peak_lambda']['mean']:6.2f}, unwinds in "
            f"{m['unwind_epochs']['mean']:5.1f} epochs, settles at a cost of "
            f"{m['settled_cost_mean']['mean']:5.1f} (budget 25); issue's case: "
            f"{m['windup_case']}"
        )
    res = {
        "model": {
            "J0": J0,
            "lambda_half": LAMBDA_HALF,
            "tau": TAU,
            "sigma": SIGMA,
            "epochs": EPOCHS,
            "cost_gone": list(GONE),
            "budget": BUDGET,
        },
        "pid_gains": GAINS.__dict__,
        "seeds": args.seeds,
        "rules": out,
        "machine": machine(),
        "date": today(),
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
