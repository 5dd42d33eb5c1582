"""Learning curves of the walker table: return, cost and every lambda against env steps, the
seeds of one env and algorithm overlaid, from ``benchmarks/results/walkers_*.json``.

    python benchmarks/plot_walkers.py            # every env x algorithm with curves
    python benchmarks/plot_walkers.py --envs neuromod/SafeWalker2dVelocity-v1

Writes ``docs/figures/walkers_<env>_<algo>_curves.png`` (three panels: the noise-free
evaluation's return, its cost with the training episodes' cost and the budget, and lambda)
and prints one JSON object last: the figures written and the runs each shows.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
FIGURES = ROOT / "docs" / "figures"


def load_runs(envs: list[str] | None) -> dict[tuple[str, str], list[dict]]:
    """(env id, algorithm and price tag) -> runs with a learning curve, by seed."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for path in sorted(RESULTS.glob("walkers_*_seed*.json")):
        for run in json.loads(path.read_text()).get("runs", []):
            if not run.get("curve") or (envs and run["env_id"] not in envs):
                continue
            tag = run["algo"]
            if (
                run.get("price", "ours") != "ours"
                or run.get("price_policy", "behaviour") != "behaviour"
            ):
                tag += f"_{run['price']}_{run['price_policy']}"
            total = run.get("config", {}).get("total_env_steps", 1_000_000)
            if total != 1_000_000:
                tag += f"_{total / 1e6:g}M"
            groups[(run["env_id"], tag)].append(run)
    return {k: sorted(v, key=lambda r: r["seed"]) for k, v in groups.items()}


def plot(env_id: str, tag: str, runs: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, run in enumerate(runs):
        c = colors[k % len(colors)]
        x = [p["env_steps"] / 1e6 for p in run["curve"]]
        label = f"seed {run['seed']}"
        axes[0].plot(x, [p["eval_return"] for p in run["curve"]], color=c, label=label)
        axes[1].plot(x, [p["eval_cost"] for p in run["curve"]], color=c, label=f"{label}, eval")
        train = [(xi, p["train_episode_cost"]) for xi, p in zip(x, run["curve"], strict=True)]
        train = [(xi, v) for xi, v in train if v is not None]
        if train:
            axes[1].plot(*zip(*train, strict=True), color=c, alpha=0.5, lw=0.8, ls=":")
        lam = run["lambda_trajectory"]
        axes[2].plot([p[0] / 1e6 for p in lam], [p[1] for p in lam], color=c, label=label)
    axes[1].axhline(25.0, color="k", ls="--", lw=1, label="budget 25")
    axes[0].set(title="noise-free return", xlabel="env steps (10^6)")
    axes[1].set(title="episode cost (eval solid; training dotted)", xlabel="env steps (10^6)")
    axes[1].set_ylim(bottom=0)
    axes[2].set(title="λ (velocity)", xlabel="env steps (10^6)")
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{env_id} · {tag} · {len(runs)} seeds", fontsize=10)
    FIGURES.mkdir(parents=True, exist_ok=True)
    out = FIGURES / f"walkers_{env_id.split('/')[-1]}_{tag}_curves.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def seed_table(groups: dict[tuple[str, str], list[dict]]) -> list[str]:
    """Markdown rows: per env and algorithm, mean ± std over seeds of the final noise-free
    evaluation's return, cost and length, the seeds within budget (upper bound and full
    length), and the training time."""
    import numpy as np

    rows = []
    for (env_id, tag), runs in sorted(groups.items()):
        ev = [r["final_eval"] for r in runs]

        def ms(key: str, digits: int = 1, ev: list[dict] = ev) -> str:
            x = np.array([e[key] for e in ev], dtype=float)
            return f"{x.mean():.{digits}f} ± {x.std():.{digits}f}"

        ok = sum(r["verdict"]["within_budget"] for r in runs)
        wall = np.mean([r["wall_s"] for r in runs]) / 60
        seeds = ", ".join(str(r["seed"]) for r in runs)
        rows.append(
            f"| `{env_id}` | {tag} | {len(runs)} ({seeds}) | {ms('return_mean')} | "
            f"{ms('cost_mean')} | {ms('length_mean', 0)} | {ok} of {len(runs)} | "
            f"{wall:.0f} min |"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", nargs="*", default=None)
    ap.add_argument("--table", action="store_true", help="also print the markdown seed table")
    args = ap.parse_args()
    written = {}
    groups = load_runs(args.envs)
    if args.table:
        print("\n".join(seed_table(groups)), file=sys.stderr)
    for (env_id, tag), runs in groups.items():
        path = plot(env_id, tag, runs)
        written[str(path.relative_to(ROOT))] = [r["seed"] for r in runs]
        print(f"{path.relative_to(ROOT)}: seeds {[r['seed'] for r in runs]}", file=sys.stderr)
    print(json.dumps({"figures": written}))


if __name__ == "__main__":
    main()
