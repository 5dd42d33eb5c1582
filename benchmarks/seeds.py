"""Neuromodulation results over seeds: a shipped scenario's full run on several seeds, kept as
``benchmarks/results/<scenario>_seeds.json`` with every seed's ``summary.json``.

    python benchmarks/seeds.py quickstart parkinson_beta kuramoto_dbsgym --seeds 0-4

Each scenario is swept by :func:`neuromod.sweep.sweep` on the local process pool (one
single-threaded run per core) into ``benchmarks/results/runs/<scenario>_seeds/`` (ignored by
git; the same command resumes, skipping finished seeds). A seed draws everything anew: the
training patients, the held-out patients (seed + 1,000,000), the learner's initialisation and
exploration. ``--set PATH=VALUE`` changes the scenario as ``neuromod sweep --set`` does
(one value each; the changed scenario is recorded in the result).

``<scenario>_seeds.json``:

- ``seeds``: one entry per seed, the run's ``summary.json`` as written (schema in
  ``docs/outputs.md``), in seed order;
- ``across_seeds``: per controller, each metric's per-seed cohort mean summarised across the
  seeds (mean and Student-t 95 % interval; ``budgets_pass``: seeds inside every budget on the
  upper bound), as ``sweep.json``'s aggregate;
- ``paired``: per seed, the learned controller against the best clinical controller inside
  every budget, Wilcoxon signed-rank over the held-out patients
  (:func:`neuromod.sweep.report.paired_comparison`);
- ``machine``, ``date``, ``commit``, ``settings``, ``wall_s``.

Beside it, ``<scenario>_seeds_curves.json``: every seed's learning curve, one row per update
(env steps, mean episode return, each channel's constrained cost and multiplier), read from
the run's ``training/metrics.jsonl``; and ``docs/figures/<scenario>_seeds_curves.png``.

Prints one JSON object on its last line: per scenario, the seeds inside every budget and the
seeds where the learned controller suppresses at least as much as the best in-budget clinical
controller.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import commit, machine, today  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
FIGURES = ROOT / "docs" / "figures"


def curves(run_dir: Path) -> list[dict[str, Any]]:
    """The learner's per-update record: return, constrained cost and lambda per channel."""
    path = run_dir / "training" / "metrics.jsonl"
    rows = []
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        m = json.loads(line)
        rows.append(
            {
                "update": m.get("update"),
                "env_steps": m.get("env_steps"),
                "episode_return": m.get("episode_return"),
                "constraint_cost": m.get("constraint_cost"),
                "budget": m.get("budget"),
                "lambda": m.get("lambda"),
            }
        )
    return rows


def plot_curves(name: str, per_seed: dict[int, list[dict[str, Any]]], path: Path) -> None:
    """Top row: the return and each constrained cost against its budget; bottom row: each
    lambda; one line per seed, against env steps."""
    import numpy as np

    from neuromod.report import plots

    first = next(iter(per_seed.values()))
    channels = list(next((r["lambda"] for r in first if r.get("lambda")), {}))
    cols = 1 + len(channels)
    fig = plots._new_figure(3.0 * cols, 5.2)
    axes = fig.subplots(2, cols, squeeze=False)

    def num(v: Any) -> float:
        return float("nan") if v is None else float(v)

    for seed, rows in sorted(per_seed.items()):
        x = np.array([num(r["env_steps"]) for r in rows])
        ret = np.array([num(r["episode_return"]) for r in rows])
        ok = np.isfinite(ret)  # updates in which no episode finished have no return
        axes[0, 0].plot(x[ok], ret[ok], lw=1, label=f"seed {seed}")
        for j, c in enumerate(channels):
            axes[0, 1 + j].plot(x, [num((r["constraint_cost"] or {}).get(c)) for r in rows], lw=1)
            axes[1, 1 + j].plot(x, [num((r["lambda"] or {}).get(c)) for r in rows], lw=1)
    axes[0, 0].set_title("episode return")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    axes[1, 0].axis("off")
    axes[1, 0].legend(handles, labels, loc="center")
    for j, c in enumerate(channels):
        b = next((r["budget"][c] for r in first if r.get("budget")), None)
        if b is not None:
            axes[0, 1 + j].axhline(b, color="#c62828", ls="--", lw=1)
        axes[0, 1 + j].set_title(f"{c} (budget dashed)")
        axes[1, 1 + j].set_title(f"lambda: {c}")
        axes[1, 1 + j].set_xlabel("env steps")
    axes[0, 0].set_xlabel("env steps")
    fig.suptitle(f"{name}: training, one line per seed")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(plots.png_bytes(fig))


def run_scenario(
    name: str, seeds: list[int], settings: list[str], workers: int | None, tag: str = ""
) -> dict:
    """``tag``: a variant's suffix (``--tag _window_fraction``): its runs go to
    ``runs/<scenario>_seeds<tag>/`` and its results to ``<scenario>_seeds<tag>.json``, so a
    variant measured beside the defaults neither overwrites nor resumes their runs."""
    from neuromod.scenario import find_scenario, load_scenario
    from neuromod.sweep import sweep
    from neuromod.sweep.report import _paired_of, _stats_of

    src = find_scenario(name)
    s = load_scenario(src)
    out = RESULTS / "runs" / f"{s.name}_seeds{tag}"
    t0 = time.perf_counter()
    result = sweep(
        s, seeds, [f"{p}" for p in settings], out, workers=workers, source=str(src), report=True
    )
    wall = time.perf_counter() - t0
    data = result.data
    summaries, per_seed = [], {}
    for r in sorted(data["runs"], key=lambda r: r["seed"]):
        f = out / r["name"] / "summary.json"
        if r["status"] != "complete" or not f.exists():
            continue
        summaries.append(json.loads(f.read_text()))
        per_seed[r["seed"]] = curves(out / r["name"])
    paired = _paired_of(summaries)
    doc = {
        "scenario": s.name,
        "source": str(src.relative_to(ROOT)) if src.is_relative_to(ROOT) else str(src),
        "settings": settings,
        "tag": tag,
        "machine": machine(),
        "date": today(),
        "commit": commit(),
        "wall_s": round(wall, 1),
        "failed": result.failed,
        "across_seeds": _stats_of(summaries),
        "paired": paired,
        "seeds": summaries,
    }
    (RESULTS / f"{s.name}_seeds{tag}.json").write_text(json.dumps(doc, indent=1) + "\n")
    (RESULTS / f"{s.name}_seeds{tag}_curves.json").write_text(
        json.dumps({"scenario": s.name, "seeds": per_seed}, indent=1) + "\n"
    )
    if any(per_seed.values()):
        plot_curves(
            s.name,
            {k: v for k, v in per_seed.items() if v},
            FIGURES / f"{s.name}_seeds{tag}_curves.png",
        )
    return {
        "seeds": [x["seed"] for x in summaries],
        "failed": result.failed,
        "learned_in_budget": paired["learned_in_budget"] if paired else None,
        "at_least_as_good": paired["at_least_as_good"] if paired else None,
        "wall_s": round(wall, 1),
    }


COLUMNS = (
    ("biomarker_pct_of_off", "beta % of off"),
    ("teed_pct_of_cdbs", "TEED % of cDBS"),
    ("offline_beta_pct_of_off", "DBS-Gym beta % of off"),
    ("amplitude_pct_of_cdbs", "DBS-Gym energy (summed amplitude) % of cDBS"),
    ("shield_interventions_pct", "shield % of periods"),
    ("seizure_burden_pct", "seizure burden (% of time)"),
    ("seizure_burden_reduction_pct", "burden reduction vs off (%)"),
    ("mean_seizure_duration_s", "mean seizure (s)"),
    ("seizures_per_hour", "seizures / h"),
    ("stimulations_per_hour", "stimulations / h"),
    ("detection_sensitivity", "detection sensitivity"),
    ("false_detections_per_hour", "false detections / h"),
    ("detection_latency_s", "detection latency (s)"),
)
"""Table columns, where the results have them (the seizure and detection ones: epilepsy)."""


def _cell(m: dict[str, Any] | None) -> str:
    if not m or m.get("mean") is None:
        return "-"
    lo, hi = m["ci95"]
    return f"{m['mean']:.1f} [{lo:.1f}, {hi:.1f}]" if m.get("n", 0) > 1 else f"{m['mean']:.1f}"


def markdown(doc: dict[str, Any]) -> str:
    """The seed table and the paired tests of one ``<scenario>_seeds.json``, as Markdown."""
    stats = doc["across_seeds"]
    cols = [(k, h) for k, h in COLUMNS if any(k in c["metrics"] for c in stats.values())]
    if not any(k == "offline_beta_pct_of_off" for k, _ in cols):  # DBS-Gym's measures only
        cols = [(k, h) for k, h in cols if k != "amplitude_pct_of_cdbs"]
    n = len(doc["seeds"])
    lines = [
        "| controller | " + " | ".join(h for _, h in cols) + " | seeds inside every budget |",
        "|---" * (len(cols) + 2) + "|",
    ]
    for name, c in stats.items():
        bp = c["budgets_pass"]
        cells = [_cell(c["metrics"].get(k)) for k, _ in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {bp['passed']} of {bp['runs']} |")
    lines.append("")
    lines.append(
        f"Mean [Student-t 95 % interval] over the {n} seeds of each seed's cohort mean; a seed "
        "is inside a budget when the one-sided 95 % upper bound across its held-out patients is."
    )
    paired = doc.get("paired")
    if paired:
        rows_ = paired["rows"]
        what = "burden" if rows_ and rows_[0].get("metric") == "symptom_pct_of_off" else "beta"
        lines += [
            "",
            "| seed | learned inside every budget | failing budgets (verdict) | comparator "
            f"| learned {what} % | its {what} % | learned TEED % | its TEED % | median diff. "
            "| Wilcoxon p (n) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in paired["rows"]:
            w = r.get("wilcoxon") or {}
            bad = {k: v for k, v in (r.get("learned_budget_verdicts") or {}).items() if v != "pass"}

            def f(v: float | None) -> str:
                return "-" if v is None else f"{v:.1f}"

            p = w.get("p_value")
            lines.append(
                f"| {r['seed']} | {'yes' if r['learned_budgets_pass'] else 'no'} | "
                f"{', '.join(f'{k} ({v})' for k, v in bad.items()) or '-'} | "
                f"{(r['best_clinical'] or 'none') + ('' if not r.get('comparator_rule') or r['comparator_rule'].startswith('inside') else ' (at no more energy)')} | "
                f"{f(r['learned_mean'])} | {f(r['clinical_mean'])} | "
                f"{f(r['learned_energy_pct'])} | {f(r['clinical_energy_pct'])} | "
                f"{f(w.get('median_difference'))} | "
                f"{'-' if p is None else f'{p:.3g}'} ({w.get('n', '-')}) |"
            )
    return "\n".join(lines)


def main() -> None:
    from neuromod.sweep import parse_seeds

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="+")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--set", dest="settings", action="append", default=[])
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--tag", default="", help="a variant's suffix for its runs and results")
    ap.add_argument(
        "--table", action="store_true", help="print the committed results as Markdown, run nothing"
    )
    ap.add_argument(
        "--plot", action="store_true", help="redraw the curves figure from the committed curves"
    )
    args = ap.parse_args()
    if args.plot:
        for name in args.scenarios:
            data = json.loads((RESULTS / f"{name}_seeds_curves.json").read_text())
            per = {int(k): v for k, v in data["seeds"].items() if v}
            plot_curves(name, per, FIGURES / f"{name}_seeds_curves.png")
        return
    if args.table:
        for name in args.scenarios:
            print(f"### {name}\n")
            print(markdown(json.loads((RESULTS / f"{name}_seeds.json").read_text())) + "\n")
        return
    out = {"machine": machine(), "date": today()}
    for name in args.scenarios:
        out[name] = run_scenario(
            name, parse_seeds(args.seeds), args.settings, args.workers, args.tag
        )
        print(name, out[name], flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
