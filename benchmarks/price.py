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
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import deque

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="(the JSON object is always printed)")
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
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
