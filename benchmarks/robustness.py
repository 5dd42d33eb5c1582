"""Robust to the patient it was not trained on: every controller on held-out patients drawn
outside the training distribution, beside its result on the usual held-out patients.

    python benchmarks/robustness.py quickstart --seeds 0-4
    python benchmarks/robustness.py quickstart --seeds 0-4 --tag _issue29_dr   # a variant's runs

Needs the seed runs of ``benchmarks/seeds.py`` (``benchmarks/results/runs/<scenario>_seeds/
seed<k>``): each seed's trained policy (its checkpoint) and every clinical controller are
evaluated, unchanged, on that seed's held-out patients shifted one way at a time:

- ``drive -30 %`` / ``drive +30 %``: the cortical drive ``C`` times 0.7 / 1.3 (Pavlides);
- ``beta peak +3 Hz`` / ``beta peak -3 Hz``: every time constant and delay scaled
  (``time_scale`` times 12/15 or 12/9: the model's nominal peak near 12 Hz moves by 3 Hz);
- ``SNR 0 dB``: the sensor 10 dB noisier than the scenario's.

Each patient keeps its own drawn parameters (``patients.scale`` multiplies them), so the
shifted cohort has the cohort's spread around a moved centre. The device recalibrates on the
shifted patient, as a clinician would program a new patient; the policy is not retrained.
Degradation = a controller's biomarker (% of off) on the shifted patients minus on the usual
ones, per seed; continuous DBS's is the yardstick (an open-loop controller degrades only
because the patient does). Writes ``benchmarks/results/<scenario>_robustness.json`` and
prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import commit, machine, today  # noqa: E402
from benchmarks.seeds import RESULTS  # noqa: E402

SHIFTS: dict[str, dict[str, Any]] = {
    "drive -30 %": {"scale": {"C": 0.7}},
    "drive +30 %": {"scale": {"C": 1.3}},
    "beta peak +3 Hz": {"scale": {"time_scale": 12.0 / 15.0}},
    "beta peak -3 Hz": {"scale": {"time_scale": 12.0 / 9.0}},
    "SNR 0 dB": {"snr_delta_db": -10.0},
}
METRICS = ("biomarker_pct_of_off", "teed_pct_of_cdbs", "energy", "side_effect", "over_suppression")


def shifted(s: Any, shift: dict[str, Any]) -> Any:
    """The scenario with its held-out patients shifted (the training side is not used)."""
    from neuromod.scenario import validate

    data = s.model_dump(mode="json", exclude_unset=True)
    if "scale" in shift:
        pat = data.setdefault("patients", {})
        pat["scale"] = {**pat.get("scale", {}), **shift["scale"]}
    if "snr_delta_db" in shift:
        data.setdefault("sensor", {})["snr_db"] = float(s.sensor.snr_db) + shift["snr_delta_db"]
    data["outputs"] = {**data.get("outputs", {}), "report": False, "log_patients": 0}
    return validate(data)


def _task(args: tuple[str, int, str]) -> dict[str, Any]:
    """One (seed, shift): every controller on the shifted held-out patients."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    from neuromod.runner import run
    from neuromod.scenario import load_scenario

    run_dir, seed, name = args
    s = load_scenario(Path(run_dir) / "scenario.toml")
    ckpt = Path(run_dir) / "training" / "checkpoint.pt"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = run(shifted(s, SHIFTS[name]), Path(tmp) / "run", checkpoint=ckpt, train=False)
        summary = res.summary
    return {"seed": seed, "shift": name, "summary": summary, "wall_s": time.perf_counter() - t0}


def _row(entry: dict[str, Any]) -> dict[str, Any]:
    out = {k: (entry.get(k) or {}).get("mean") for k in METRICS}
    out["budgets_pass"] = entry.get("budgets_pass")
    out["budget_verdicts"] = entry.get("budget_verdicts")
    return out


def analyse(nominal: dict[int, dict], results: list[dict]) -> dict[str, Any]:
    from neuromod.runner import mean_ci95

    table: dict[str, Any] = {}
    for name in dict.fromkeys(r["shift"] for r in results):
        mine = [r for r in results if r["shift"] == name]
        ctrls = list(next(iter(nominal.values()))["controllers"])
        per: dict[str, Any] = {}
        for c in ctrls:
            if c == "off":
                continue
            deg, vals, passed = [], [], 0
            for r in mine:
                a = r["summary"]["controllers"].get(c)
                b = nominal[r["seed"]]["controllers"].get(c)
                if not a or not b:
                    continue
                x, y = a["biomarker_pct_of_off"]["mean"], b["biomarker_pct_of_off"]["mean"]
                vals.append(x)
                deg.append(x - y)
                passed += bool(a.get("budgets_pass"))
            per[c] = {
                "biomarker_pct_of_off": mean_ci95(vals),
                "degradation_points": mean_ci95(deg),
                "budgets_pass": {"passed": passed, "runs": len(deg)},
            }
        table[name] = per
    return table


def seed_dir(root: Path, seed: int) -> Path | None:
    """Seed ``seed``'s finished run under ``root``: ``seed<k>`` or, for a run with settings,
    ``seed<k>__<setting>=<value>...`` (None: none finished)."""
    for d in [root / f"seed{seed}", *sorted(root.glob(f"seed{seed}__*"))]:
        if (d / "summary.json").exists():
            return d
    return None


def main() -> None:
    from neuromod.sweep import parse_seeds

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="+")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--shifts", nargs="*", default=list(SHIFTS))
    ap.add_argument(
        "--tag", default="", help="the seed runs of a variant (benchmarks/seeds.py --tag)"
    )
    args = ap.parse_args()
    out: dict[str, Any] = {"machine": machine(), "date": today()}
    for scen in args.scenarios:
        root = RESULTS / "runs" / f"{scen}_seeds{args.tag}"
        dirs = {k: seed_dir(root, k) for k in parse_seeds(args.seeds)}
        seeds = [k for k, d in dirs.items() if d is not None]
        nominal = {k: json.loads((dirs[k] / "summary.json").read_text()) for k in seeds}
        tasks = [(str(dirs[k]), k, name) for k in seeds for name in args.shifts]
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(_task, tasks))
        table = analyse(nominal, results)
        doc = {
            "scenario": scen,
            "tag": args.tag,
            "seeds": seeds,
            "shifts": {k: SHIFTS[k] for k in args.shifts},
            "machine": machine(),
            "date": today(),
            "commit": commit(),
            "wall_s": round(time.perf_counter() - t0, 1),
            "table": table,
            "nominal": {
                k: {c: _row(e) for c, e in v["controllers"].items()} for k, v in nominal.items()
            },
            "runs": [
                {
                    "seed": r["seed"],
                    "shift": r["shift"],
                    "wall_s": round(r["wall_s"], 1),
                    "controllers": {c: _row(e) for c, e in r["summary"]["controllers"].items()},
                }
                for r in results
            ],
        }
        (RESULTS / f"{scen}_robustness{args.tag}.json").write_text(json.dumps(doc, indent=1) + "\n")
        out[scen] = {
            name: {
                c: round(v["degradation_points"]["mean"], 2)
                for c, v in per.items()
                if v["degradation_points"]["mean"] is not None
            }
            for name, per in table.items()
        }
        print(scen, out[scen], flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
