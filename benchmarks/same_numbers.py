"""Do two runs give the same numbers? Compare two ``summary.json`` files leaf by leaf.

    python benchmarks/same_numbers.py RUN_BEFORE RUN_AFTER [--out FILE]
        [--before-commit SHA] [--after-commit SHA]

For a refactor's "same seed, same numbers" check: run ``neuromod run scenarios/quickstart.toml``
at the commit before and after it, then compare. Every number and string under
``controllers``, ``training``, ``budgets``, ``limits``, ``cost_names`` and the run's identity
(``scenario``, ``seed``, ``held_out_seed``, ``n_patients``) must be equal; what depends on
the machine and the moment (``timing``, ``machine``, ``versions``, ``wall_s`` and other
timings, paths) is left out. Prints the differences, then one JSON object on its last line
(``identical``: true when there are none).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from benchmarks._common import commit, machine, today  # noqa: E402

COMPARED = (
    "scenario",
    "seed",
    "held_out_seed",
    "n_patients",
    "episodes_per_patient",
    "cost_names",
    "budgets",
    "limits",
    "controllers",
    "training",
)
"""The summary's keys that a refactor must leave unchanged."""
MOMENTARY = {
    "timing",
    "wall_s",
    "seconds",
    "elapsed_s",
    "steps_per_s",
    "run_dir",
    "path",
    "checkpoint",
}
"""Keys (at any depth) that measure the machine or the moment, not the run."""


def leaves(x: Any, path: str = "") -> dict[str, Any]:
    """Flatten nested dicts and lists into ``{dotted.path: value}``, momentary keys left out."""
    out: dict[str, Any] = {}
    if isinstance(x, dict):
        for k, v in x.items():
            if str(k) not in MOMENTARY:
                out.update(leaves(v, f"{path}.{k}" if path else str(k)))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out.update(leaves(v, f"{path}[{i}]"))
    else:
        out[path] = x
    return out


def same(a: Any, b: Any) -> bool:
    """Equal, with NaN equal to NaN."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def compare(before: dict, after: dict) -> list[dict[str, Any]]:
    """Each compared leaf that differs or exists on one side only."""
    la = leaves({k: before.get(k) for k in COMPARED})
    lb = leaves({k: after.get(k) for k in COMPARED})
    return [
        {"path": p, "before": la.get(p), "after": lb.get(p)}
        for p in sorted(set(la) | set(lb))
        if p not in la or p not in lb or not same(la[p], lb[p])
    ]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--before-commit", default=None, help="the commit RUN_BEFORE ran at")
    ap.add_argument("--after-commit", default=None, help="the commit RUN_AFTER ran at")
    args = ap.parse_args(argv)
    before = json.loads((args.before / "summary.json").read_text())
    after = json.loads((args.after / "summary.json").read_text())
    diffs = compare(before, after)
    for d in diffs[:50]:
        print(f"{d['path']}: {d['before']!r} -> {d['after']!r}")
    out = {
        "benchmark": "same_numbers",
        "scenario": after.get("scenario"),
        "seed": after.get("seed"),
        "compared_leaves": len(leaves({k: after.get(k) for k in COMPARED})),
        "differences": len(diffs),
        "identical": not diffs,
        "first_differences": diffs[:20],
        "before_commit": args.before_commit,
        "after_commit": args.after_commit,
        "before_complete": bool(before.get("complete")),
        "after_complete": bool(after.get("complete")),
        "machine": machine(),
        "date": today(),
        "commit": commit(),
    }
    if args.out is not None:
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
