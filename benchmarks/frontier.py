"""Each clinical family's frontier under per-patient programming, and where the learned
controller sits against it.

    python benchmarks/frontier.py quickstart --seeds 0-4

For each seed, the scenario's held-out cohort is built and programmed exactly as the seed's
run did (same calibration, same programming session), and every clinical family is
evaluated over its main setting, scaled per patient from the patient's own program:

- ``cdbs``: the amplitude at a multiple of the patient's programmed cDBS amplitude (capped at
  the upper limit);
- ``single_threshold``: the programmed threshold times a factor (lower: more stimulation);
- ``dual_threshold``: both programmed thresholds times a factor;
- ``pi``: the programmed set-point times a factor;
- ``responsive`` (with a detector): the burst amplitude at a multiple of the programmed one.

The programmed setting itself (factor 1) is one of the points. Off (no
stimulation, 100 % of off at 0 energy) starts every family's curve. The learned controller's
point comes from the seed's run in ``benchmarks/results/<scenario>_seeds.json`` (the same
patients, noise and programs). It lies **outside** a family's frontier when its symptom
(beta, or the seizure burden in epilepsy) is below the family's curve at the learned
controller's energy, the curve interpolated linearly between the family's points on their
lower convex hull (an intermediate setting is assumed to do as well as the straight line
between two tested ones, which favours the family). The verdict carries its uncertainty: the
same comparison is made patient by patient (each patient's own family curve at the learned
controller's energy for that patient, minus its symptom), and the learned controller is
*outside* when the 95 % interval of these margins lies above 0, *on the frontier* when it
holds 0, *inside* when it lies below.

Writes ``benchmarks/results/<scenario>_families_frontier.json`` and
``docs/figures/<scenario>_frontier.png``; prints one JSON object last (per seed, the
families the learned controller lies outside of).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import commit, machine, today  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
FIGURES = ROOT / "docs" / "figures"

SWEEPS: dict[str, tuple[float, ...]] = {
    "cdbs": (0.3, 0.45, 0.6, 0.75, 1.0, 1.25),
    "single_threshold": (0.7, 0.85, 1.0, 1.2, 1.5),
    "dual_threshold": (0.6, 0.8, 1.0, 1.25, 1.6),
    "pi": (0.5, 0.75, 1.0, 1.25, 1.6),
    "responsive": (0.4, 0.6, 0.8, 1.0),
}
"""Each family's sweep: factors of the programmed amplitude, threshold or set-point (1: the
programmed setting; amplitudes capped at the patient's upper limit)."""


def swept_program(program: Any, family: str, x: float) -> Any:
    """The patients' program with the family's main setting scaled by ``x``."""
    p = program
    if family in ("cdbs", "responsive"):
        amp = np.minimum(p.cdbs_ma * x, p.upper_ma)
        return dataclasses.replace(p, cdbs_ma=amp, lower_ma=np.minimum(p.lower_ma, amp))
    if family == "single_threshold":
        return dataclasses.replace(p, single_threshold=p.single_threshold * x)
    if family == "dual_threshold":
        return dataclasses.replace(p, dual_lower=p.dual_lower * x, dual_upper=p.dual_upper * x)
    if family == "pi":
        return dataclasses.replace(p, pi_setpoint=p.pi_setpoint * x)
    raise ValueError(family)


def _mean(m: dict[str, Any], key: str) -> float | None:
    v = m.get(key)
    return None if not isinstance(v, dict) else v.get("mean")


def lower_hull(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The lower convex hull of (energy, symptom) points, by energy (monotone chain)."""
    pts = sorted(set(points))
    hull: list[tuple[float, float]] = []
    for p in pts:
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) <= 0:
                hull.pop()
            else:
                break
        hull.append(p)
    # Only the part that falls with energy is a frontier (more energy for more symptom is not).
    best = [hull[0]]
    for p in hull[1:]:
        if p[1] < best[-1][1]:
            best.append(p)
    return best


def frontier_at(hull: list[tuple[float, float]], energy: float) -> float:
    """The family's symptom at ``energy`` on its hull (flat beyond its last point)."""
    if energy <= hull[0][0]:
        return hull[0][1]
    for (x1, y1), (x2, y2) in zip(hull, hull[1:], strict=False):
        if energy <= x2:
            return y1 + (y2 - y1) * (energy - x1) / (x2 - x1)
    return hull[-1][1]


def evaluate_seed(name: str, seed: int, families: list[str]) -> dict[str, Any]:
    from neuromod.controllers import make_controller
    from neuromod.runner import NeuromodEvaluator, NullRecorder, QuietProgress
    from neuromod.scenario import load_scenario
    from neuromod.sweep.report import paired_metric

    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    s = s.model_copy(update={"seed": seed})
    r = s.resolved()
    ev = NeuromodEvaluator(s, NullRecorder(), QuietProgress())
    if ev.program is None:
        raise SystemExit(f"{name}: not programmed per patient ([programming] mode)")
    kw = {"limits": ev.limits, "dt_s": ev.dt_s}
    ev.evaluate("off", make_controller("off", **kw))
    out: dict[str, Any] = {"seed": seed, "families": {}}
    metric = None
    for fam in families:
        rows = []
        for x in SWEEPS[fam]:
            prog = swept_program(ev.program, fam, x)
            ctrl = make_controller(fam, getattr(r.baselines, fam), program=prog, **kw)
            m = ev.metrics(ev.evaluate(f"{fam}_{x}", ctrl), s.budget_map())
            metric = metric or paired_metric({"controllers": {"x": m}})
            per = m.get("per_patient") or {}
            rows.append(
                {
                    "setting": x,
                    "per_patient": {
                        "symptom_pct_of_off": per.get(metric),
                        "teed_pct_of_cdbs": per.get("teed_pct_of_cdbs"),
                    },
                    "symptom_pct_of_off": _mean(m, metric),
                    "symptom_ci95": (m.get(metric) or {}).get("ci95"),
                    "teed_pct_of_cdbs": _mean(m, "teed_pct_of_cdbs"),
                    "side_effect": _mean(m, "side_effect"),
                    "budgets_pass": m.get("budgets_pass"),
                    "budget_verdicts": m.get("budget_verdicts"),
                    "hard_limit_violations": m["hard_limit_violations"]["total"],
                }
            )
        out["families"][fam] = rows
    out["metric"] = metric
    return out


def place_learned(seed_doc: dict[str, Any], summary: dict[str, Any] | None) -> None:
    """The learned controller's point and, per family, whether it lies outside."""
    if summary is None:
        seed_doc["learned"] = None
        return
    from neuromod.sweep.report import learned_name

    name = learned_name(summary)
    m = summary["controllers"][name]
    y, e = _mean(m, seed_doc["metric"]), _mean(m, "teed_pct_of_cdbs")
    seed_doc["learned"] = {
        "name": name,
        "symptom_pct_of_off": y,
        "teed_pct_of_cdbs": e,
        "budgets_pass": m.get("budgets_pass"),
    }
    per = m.get("per_patient") or {}
    ly = np.asarray(per.get(seed_doc["metric"]) or [], dtype=float)
    le = np.asarray(per.get("teed_pct_of_cdbs") or [], dtype=float)
    verdicts = {}
    for fam, rows in seed_doc["families"].items():
        pts = [(0.0, 100.0)] + [
            (r["teed_pct_of_cdbs"], r["symptom_pct_of_off"])
            for r in rows
            if r["teed_pct_of_cdbs"] is not None and r["symptom_pct_of_off"] is not None
        ]
        hull = lower_hull(pts)
        at = frontier_at(hull, e)
        v = {"frontier_at_learned_energy": at, "margin_pct_points": at - y}
        v.update(patient_margins(rows, ly, le))
        # Outside when the patients' margins are above 0 on their 95 % lower bound; on the
        # frontier when the interval holds 0; inside when it lies below.
        lo, hi = v["margin_ci95"]
        v["verdict"] = "outside" if lo > 0 else ("inside" if hi < 0 else "on the frontier")
        v["outside"] = bool(lo > 0)
        verdicts[fam] = v
    seed_doc["learned_vs_frontier"] = verdicts


def patient_margins(rows: list[dict[str, Any]], ly: np.ndarray, le: np.ndarray) -> dict[str, Any]:
    """Patient by patient (the same patients and noise for every controller): the family's
    frontier through that patient's own points at the learned controller's energy for that
    patient, minus the learned controller's symptom; mean and Student-t 95 % interval."""
    from scipy import stats

    margins = []
    for i in range(len(ly)):
        pts = [(0.0, 100.0)]
        for r in rows:
            pp = r.get("per_patient") or {}
            ys, es = pp.get("symptom_pct_of_off"), pp.get("teed_pct_of_cdbs")
            if ys is None or es is None or i >= len(ys):
                continue
            if ys[i] is not None and es[i] is not None and np.isfinite([ys[i], es[i]]).all():
                pts.append((float(es[i]), float(ys[i])))
        if len(pts) > 1 and np.isfinite([ly[i], le[i]]).all():
            margins.append(frontier_at(lower_hull(pts), float(le[i])) - float(ly[i]))
    d = np.asarray(margins)
    if d.size < 2:
        return {
            "margin_patients": int(d.size),
            "margin_mean": None,
            "margin_ci95": [-np.inf, np.inf],
        }
    half = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
    mean = float(d.mean())
    return {
        "margin_patients": int(d.size),
        "margin_mean": mean,
        "margin_ci95": [mean - half, mean + half],
    }


def plot(name: str, doc: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = doc["seeds"]
    fams = list(seeds[0]["families"])
    width = max(3.2 * len(seeds), 6.5)
    fig, axes = plt.subplots(1, len(seeds), figsize=(width, 3.4), sharey=True, squeeze=False)
    axes = axes[0]
    colours = dict(zip(fams, ["C0", "C1", "C2", "C3", "C4"], strict=False))
    for ax, sd in zip(axes, seeds, strict=True):
        for fam in fams:
            rows = sd["families"][fam]
            xs = [0.0] + [r["teed_pct_of_cdbs"] for r in rows]
            ys = [100.0] + [r["symptom_pct_of_off"] for r in rows]
            order = np.argsort(xs)
            ax.plot(np.array(xs)[order], np.array(ys)[order], "o-", ms=3, c=colours[fam], label=fam)
            prog = [r for r in rows if r["setting"] == 1.0]
            if prog:
                ax.plot(prog[0]["teed_pct_of_cdbs"], prog[0]["symptom_pct_of_off"], "s", ms=6,
                        mfc="none", c=colours[fam])  # fmt: skip
        lr = sd.get("learned")
        if lr:
            ax.plot(lr["teed_pct_of_cdbs"], lr["symptom_pct_of_off"], "k*", ms=12, label="learned")
        ax.set_title(f"seed {sd['seed']}", fontsize=9)
        ax.set_xlabel("TEED % of cDBS ref.")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(("seizure burden" if "symptom" in doc["metric"] else "beta") + " % of off")
    axes[-1].legend(fontsize=7)
    fig.suptitle(
        f"{name}: clinical families under per-patient programming (square: programmed)",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    from neuromod.sweep import parse_seeds

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--plot", action="store_true", help="redraw the figure from the results")
    ap.add_argument(
        "--place",
        action="store_true",
        help="evaluate nothing: place the learned controller of the committed seed runs "
        "against the committed frontiers, and redraw",
    )
    ap.add_argument(
        "--tag",
        default="",
        help="with --place: the learned controller of a variant's seed runs "
        "(<scenario>_seeds<tag>.json), written to <scenario>_families_frontier<tag>.json",
    )
    args = ap.parse_args()
    dest = RESULTS / f"{args.scenario}_families_frontier.json"
    if args.plot:
        plot(args.scenario, json.loads(dest.read_text()), FIGURES / f"{args.scenario}_frontier.png")
        return
    if args.place:
        doc = json.loads(dest.read_text())
        runs = json.loads((RESULTS / f"{args.scenario}_seeds{args.tag}.json").read_text())["seeds"]
        by = {x["seed"]: x for x in runs}
        for sd in doc["seeds"]:
            place_learned(sd, by.get(sd["seed"]))
        doc["learned_from"] = f"{args.scenario}_seeds{args.tag}.json"
        out = RESULTS / f"{args.scenario}_families_frontier{args.tag}.json"
        out.write_text(json.dumps(doc, indent=1) + "\n")
        plot(args.scenario, doc, FIGURES / f"{args.scenario}_frontier{args.tag}.png")
        print(json.dumps(_verdicts(doc)))
        return
    from neuromod.scenario import load_scenario

    s = load_scenario(ROOT / "scenarios" / f"{args.scenario}.toml")
    families = [f for f in SWEEPS if f in s.controllers()]
    seeds_file = RESULTS / f"{args.scenario}_seeds.json"
    by_seed = {}
    if seeds_file.exists():
        by_seed = {x["seed"]: x for x in json.loads(seeds_file.read_text())["seeds"]}
    t0 = time.perf_counter()
    docs = []
    for seed in parse_seeds(args.seeds):
        sd = evaluate_seed(args.scenario, seed, families)
        place_learned(sd, by_seed.get(seed))
        docs.append(sd)
        print(seed, {k: v["verdict"] for k, v in (sd.get("learned_vs_frontier") or {}).items()},
              flush=True)  # fmt: skip
    doc = {
        "scenario": args.scenario,
        "metric": docs[0]["metric"],
        "sweeps": {f: SWEEPS[f] for f in families},
        "machine": machine(),
        "date": today(),
        "commit": commit(),
        "wall_s": round(time.perf_counter() - t0, 1),
        "seeds": docs,
    }
    dest.write_text(json.dumps(doc, indent=1) + "\n")
    plot(args.scenario, doc, FIGURES / f"{args.scenario}_frontier.png")
    print(json.dumps({**_verdicts(doc), "wall_s": doc["wall_s"]}))


def _verdicts(doc: dict[str, Any]) -> dict[str, Any]:
    """Per seed, the families the learned controller lies outside of and inside of."""
    seeds = {}
    for sd in doc["seeds"]:
        v = sd.get("learned_vs_frontier") or {}
        seeds[str(sd["seed"])] = {f: x["verdict"] for f, x in v.items()}
    return {"scenario": doc["scenario"], "seeds": seeds}


if __name__ == "__main__":
    main()
