"""Learner variants side by side, from ``benchmarks/results/<scenario>_seeds<tag>.json``.

    python benchmarks/compare_variants.py quickstart "" _issue29_wf _issue29_box

Per variant (a ``benchmarks/seeds.py --tag``; "" the untagged file): the learned controller's
metrics across seeds (mean and Student-t 95 % interval), the seeds inside every budget, the
seeds where it suppresses at least as much as the best in-budget clinical controller and
where it is better at no more energy, and its shield interventions. Prints one JSON object
on its last line.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

RESULTS = Path(__file__).resolve().parent / "results"
METRICS = (
    "biomarker_pct_of_off",
    "teed_pct_of_cdbs",
    "seizure_burden_reduction_pct",
    "shield_interventions_pct",
)


def learned_name(doc: dict) -> str:
    names = list(doc["across_seeds"])
    return next(n for n in names if n in ("ppo_lag", "a2c_lag", "learned"))


def summary(scenario: str, tag: str) -> dict:
    doc = json.loads((RESULTS / f"{scenario}_seeds{tag}.json").read_text())
    name = learned_name(doc)
    a = doc["across_seeds"][name]
    row: dict = {"tag": tag or "(untagged)", "commit": doc.get("commit"), "date": doc.get("date")}
    for k in METRICS:
        st = a["metrics"].get(k)
        if st is not None and st.get("mean") is not None:
            row[k] = {"mean": round(st["mean"], 2), "ci95": [round(x, 2) for x in st["ci95"]]}
    row["budgets_pass"] = a.get("budgets_pass")
    p = doc.get("paired") or {}
    row["at_least_as_good"] = p.get("at_least_as_good")
    rows = p.get("rows", [])
    row["better_at_no_more_energy"] = sum(bool(r.get("better_at_no_more_energy")) for r in rows)
    row["comparators"] = [r.get("comparator") for r in rows]
    return row


def main() -> None:
    scenario, tags = sys.argv[1], sys.argv[2:] or [""]
    out = {"scenario": scenario, "variants": [summary(scenario, t) for t in tags]}
    for r in out["variants"]:
        print(json.dumps(r))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
