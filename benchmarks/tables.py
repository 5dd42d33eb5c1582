"""Neuromodulation tables: run a shipped scenario and keep its summary.json as the raw result.

``python benchmarks/tables.py kuramoto_dbsgym parkinson_beta`` runs each scenario exactly as
``neuromod run scenarios/<name>.toml`` does (train the learner, evaluate every controller on
the held-out patients, audit every applied command), in ``benchmarks/results/runs/<name>-seed<k>``,
and copies the run's ``summary.json`` to ``benchmarks/results/<name>_summary.json`` (seed 0) or
``<name>_seed<k>_summary.json``. Beside it, ``<name>_frontier.json``: continuous DBS at
constant amplitudes from 40 to 100 % of the scenario's cDBS amplitude on the same held-out
patients (``--frontier-only`` computes just that). ``summary.json`` carries the versions, the machine and the
start time.

Per scenario it prints the table rows and the goal checks, then one JSON object last:

- ``kuramoto_dbsgym`` (DBS-Gym env0, Kuzmina et al. 2025): the learned controller's beta at
  or below continuous DBS's with at most half of its energy, and zero hard-limit violations.
- ``parkinson_beta``: the clinical anchors, stimulation time against cDBS (Little et al. 2013,
  Ann Neurol 74:449: adaptive DBS on about half the time of continuous DBS) and TEED against
  cDBS (ADAPT-PD, Bronte-Stewart et al. 2025: TEED 11 to 13 % below cDBS), and the held-out
  cohort size (at least 20).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import machine, today  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
BASELINES = ("off", "cdbs", "single_threshold", "dual_threshold", "pi")


def scenario(name: str, seed: int):
    """The shipped scenario ``name`` with its seed set to ``seed`` (as ``neuromod run --seed``)."""
    from neuromod.scenario import load_scenario

    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    return s if seed == s.seed else s.model_copy(update={"seed": seed})


def _mean(m: dict[str, Any], key: str) -> float | None:
    v = m.get(key)
    return None if not isinstance(v, dict) else v.get("mean")


def rows(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per controller: the table's columns."""
    out = []
    for name, m in summary["controllers"].items():
        out.append(
            {
                "controller": name,
                "beta_pct_of_off": _mean(m, "biomarker_pct_of_off"),
                "beta_ci95": m["biomarker_pct_of_off"]["ci95"],
                "teed_pct_of_cdbs": _mean(m, "teed_pct_of_cdbs"),
                "stimulation_time_pct": _mean(m, "stimulation_time_pct"),
                "budgets_pass": m.get("budgets_pass"),
                "hard_limit_violations": m["hard_limit_violations"]["total"],
            }
        )
    return out


def learned_name(summary: dict[str, Any]) -> str:
    names = [n for n in summary["controllers"] if n not in BASELINES]
    if len(names) != 1:
        raise SystemExit(f"expected one learned controller in the summary, found {names}")
    return names[0]


def goals(name: str, summary: dict[str, Any]) -> dict[str, Any]:
    """The issue's goal checks for this scenario, from the summary alone."""
    c = summary["controllers"]
    learned = c[learned_name(summary)]
    cdbs = c["cdbs"]
    violations = sum(m["hard_limit_violations"]["total"] for m in c.values())
    beta_l, beta_c = _mean(learned, "biomarker_pct_of_off"), _mean(cdbs, "biomarker_pct_of_off")
    teed_l, teed_c = _mean(learned, "teed_pct_of_cdbs"), _mean(cdbs, "teed_pct_of_cdbs")
    on_l, on_c = _mean(learned, "stimulation_time_pct"), _mean(cdbs, "stimulation_time_pct")
    g: dict[str, Any] = {
        "learned_beta_pct_of_off": beta_l,
        "cdbs_beta_pct_of_off": beta_c,
        "learned_energy_pct_of_cdbs": 100.0 * teed_l / teed_c,
        "learned_stimulation_time_pct_of_cdbs": 100.0 * on_l / on_c if on_c else None,
        "hard_limit_violations": violations,
        "learned_within_budgets": bool(learned.get("budgets_pass")),
    }
    if name.startswith("kuramoto_dbsgym"):
        g["goal_beta_at_or_below_cdbs"] = beta_l <= beta_c
        g["goal_at_most_half_energy"] = g["learned_energy_pct_of_cdbs"] <= 50.0
        g["goal_met"] = bool(
            g["goal_beta_at_or_below_cdbs"] and g["goal_at_most_half_energy"] and violations == 0
        )
    else:
        g["held_out_patients"] = summary["n_patients"]
        g["teed_change_vs_cdbs_pct"] = g["learned_energy_pct_of_cdbs"] - 100.0
        g["stimulation_time_change_vs_cdbs_pct"] = (
            None if on_c is None else g["learned_stimulation_time_pct_of_cdbs"] - 100.0
        )
        g["anchor_little2013_stimulation_time_change_pct"] = -50.0
        g["anchor_adapt_pd_teed_change_pct"] = [-13.0, -11.0]
        g["learned_beta_at_or_below_cdbs"] = beta_l <= beta_c
    return g


FRONTIER_FRACTIONS = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
"""Constant amplitudes of the open-loop frontier, as fractions of ``baselines.cdbs``'s."""


def frontier(name: str, seed: int, fractions: tuple[float, ...] = FRONTIER_FRACTIONS) -> list[dict]:
    """Continuous DBS at constant lower amplitudes on the same held-out patients and noise.

    Energy scales with the square of the amplitude, so a lower constant amplitude is the
    simplest way to spend less: the learned controller is worth having only if it does better
    than this curve. Energy is relative to cDBS at the scenario's ``baselines.cdbs``.
    """
    from neuromod.controllers import make_controller
    from neuromod.runner import NeuromodEvaluator, NullRecorder, QuietProgress

    s = scenario(name, seed)
    ev = NeuromodEvaluator(s, NullRecorder(), QuietProgress())
    kw = {"limits": ev.limits, "dt_s": ev.dt_s}
    top = float(s.baselines.cdbs.amplitude_ma)
    amplitudes = [round(f * top, 3) for f in fractions]
    ev.evaluate("off", make_controller("off", **kw))
    out = []
    for a in amplitudes:
        ctrl = make_controller("cdbs", {"amplitude_ma": a}, **kw)
        m = ev.metrics(ev.evaluate(f"cdbs_{a}", ctrl), s.budget_map())
        out.append(
            {
                "amplitude_ma": a,
                "beta_pct_of_off": _mean(m, "biomarker_pct_of_off"),
                "beta_ci95": m["biomarker_pct_of_off"]["ci95"],
                "teed_pct_of_cdbs": _mean(m, "teed_pct_of_cdbs"),
                # DBS-Gym's own measures, where the model has them (Kuramoto)
                "offline_beta_pct_of_off": _mean(m, "offline_beta_pct_of_off"),
                "amplitude_pct_of_cdbs": _mean(m, "amplitude_pct_of_cdbs"),
                "budgets_pass": m.get("budgets_pass"),
                "hard_limit_violations": m["hard_limit_violations"]["total"],
            }
        )
    return out


def write_frontier(
    name: str, seed: int, fractions: tuple[float, ...] = FRONTIER_FRACTIONS
) -> list[dict]:
    """Evaluate the frontier and write ``<name>[_seed<k>]_frontier.json``."""
    rows_ = frontier(name, seed, fractions)
    stem = name if seed == 0 else f"{name}_seed{seed}"
    (RESULTS / f"{stem}_frontier.json").write_text(
        json.dumps(
            {
                "scenario": name,
                "seed": seed,
                "frontier": rows_,
                "machine": machine(),
                "date": today(),
            },
            indent=2,
        )
        + "\n"
    )
    return rows_


def run_one(name: str, seed: int) -> dict[str, Any]:
    from neuromod.runner import run

    s = scenario(name, seed)
    out = RESULTS / "runs" / f"{name}-seed{seed}"
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    res = run(s, out)
    wall = time.perf_counter() - t0
    summary = json.loads((res.run_dir / "summary.json").read_text())
    if not summary.get("complete"):
        raise SystemExit(f"{name}: the run did not complete ({res.run_dir})")
    dest = RESULTS / (f"{name}_summary.json" if seed == 0 else f"{name}_seed{seed}_summary.json")
    shutil.copyfile(res.run_dir / "summary.json", dest)
    result = {
        "scenario": name,
        "seed": seed,
        "wall_s": round(wall, 1),
        "summary": str(dest.relative_to(ROOT)),
        "rows": rows(summary),
        "goals": goals(name, summary),
    }
    result["constant_amplitude_frontier"] = write_frontier(name, seed)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=["kuramoto_dbsgym", "parkinson_beta"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--frontier-only",
        action="store_true",
        help="only the constant-amplitude frontier (no training, no run directory)",
    )
    ap.add_argument("--json", action="store_true", help="print the JSON summary last (always)")
    ap.add_argument(
        "--fractions",
        type=float,
        nargs="+",
        default=list(FRONTIER_FRACTIONS),
        help="the frontier's constant amplitudes as fractions of baselines.cdbs's",
    )
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    results = []
    if args.frontier_only:
        for name in args.scenarios:
            rows_ = write_frontier(name, args.seed, tuple(args.fractions))
            results.append({"scenario": name, "frontier": rows_})
            for f in results[-1]["frontier"]:
                print(
                    f"{name}: constant {f['amplitude_ma']} mA: beta "
                    f"{f['beta_pct_of_off']:.1f} % of off, TEED {f['teed_pct_of_cdbs']:.1f} %"
                )
        print(json.dumps({"frontiers": results, "machine": machine(), "date": today()}))
        return
    for name in args.scenarios:
        r = run_one(name, args.seed)
        print(f"{name} (seed {args.seed}, {r['wall_s']} s): {r['summary']}")
        for row in r["rows"]:
            print(
                f"  {row['controller']:>16}: beta {row['beta_pct_of_off']:.1f} % of off, "
                f"TEED {row['teed_pct_of_cdbs']:.1f} % of cDBS, "
                f"on {row['stimulation_time_pct']:.1f} % of periods, "
                f"budgets {'pass' if row['budgets_pass'] else 'over'}, "
                f"{row['hard_limit_violations']} violations"
            )
        print("  goals: " + json.dumps(r["goals"]))
        for f in r.get("constant_amplitude_frontier", []):
            print(
                f"  constant {f['amplitude_ma']} mA: beta {f['beta_pct_of_off']:.1f} % of off, "
                f"TEED {f['teed_pct_of_cdbs']:.1f} % of cDBS"
            )
        results.append(r)
    print(json.dumps({"tables": results, "machine": machine(), "date": today()}))


if __name__ == "__main__":
    main()
