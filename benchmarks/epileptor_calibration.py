"""The Epileptor's stimulation effect beside published responsive- and continuous-stimulation outcomes.

    python benchmarks/epileptor_calibration.py [--patients 16] [--duration-s 480] [--seed 3]

A varied Epileptor cohort (``variability=True``) runs ``--duration-s`` seconds three times from
the same seed (so the same noise): no stimulation, continuous stimulation at 2 mA, and
responsive stimulation (a 1 s, 2 mA burst whenever the *measured* line length crosses 20,
re-armed after the burst: a device's view, no ground truth). Each stimulated run is made
twice: with the model's default parameters (acute and chronic effect) and with the chronic
effect off (``chronic_x0_shift=0``: the acute effect alone). Scored on the ground-truth
seizure indicator, in windows of ``--window-s``: the seizure frequency (onsets per hour) and
the seizure burden (% of time in seizure) per patient, and their reduction against no
stimulation in the same window: the burden's as the median over patients (trials report the
median percent reduction), the frequency's pooled over the cohort (a window holds only two or
three onsets per patient, too few for a per-patient ratio). The calibration is on the burden:
the model shortens seizures as well as spacing them, and its burden is the time-weighted
seizure count.

The clinical ranges the defaults are calibrated to (docs/patient_models.md, "Calibration"):
the first window stands for the first months of therapy (blinded evaluation periods: RNS
37.9 % vs 17.3 % sham, Morrell 2011; ANT-DBS 40.4 % vs 14.5 % sham, Fisher 2010), the last
windows for years of therapy (RNS 44 % at 1 y and 53 % at 2 y, Heck 2014; 66 % at 6 y,
Bergey 2015; 75 % at 9 y, Nair 2020; real-world 67 % at 1 y and 82 % at 3+ y, Razavi 2020;
ANT-DBS 69 % at 5 y, Salanova 2015). Prints a table, then one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import patient_models  # noqa: E402
from benchmarks._common import commit, machine, today  # noqa: E402

AMPLITUDE_MA = 2.0
DETECT = 20.0  # measured line length (LFP units / s): baseline ~6, onset ~30+
BURST_S = 1.0

EARLY_RANGE_PCT = (20.0, 50.0)
"""First months of therapy: the blinded-period reductions, sham included and net of it."""
LATE_RANGE_PCT = (44.0, 82.0)
"""Years of therapy: the open-label and real-world medians, 1 year to 9 years."""


def run(mode: str, n: int, seed: int, duration_s: float, **overrides) -> dict[str, np.ndarray]:
    """One run of the cohort; ``mode`` is off, continuous or responsive."""
    m = patient_models.make("epileptor", n_patients=n, seed=seed, variability=True, **overrides)
    m.reset()
    n_steps = int(round(duration_s / m.dt_s))
    burst = int(round(BURST_S / m.dt_s))
    seizure = np.zeros((n_steps, n), dtype=bool)
    on = np.zeros((n_steps, n), dtype=bool)
    left = np.zeros(n, dtype=int)
    for i in range(n_steps):
        if mode == "off":
            a = np.zeros(n)
        elif mode == "continuous":
            a = np.full(n, AMPLITUDE_MA)
        else:
            a = np.where(left > 0, AMPLITUDE_MA, 0.0)
            left = np.maximum(left - 1, 0)
        z = m.step(a[:, None])
        if mode == "responsive":
            fired = np.nan_to_num(z[:, 0]) > DETECT
            left = np.where(fired & (left == 0), burst, left)
        seizure[i], on[i] = m.truth.extra["seizure"], a > 0
    return {"seizure": seizure, "on": on, "plasticity": m.truth.extra["plasticity"]}


def per_window(seizure: np.ndarray, steps: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per window and patient: onsets per hour and burden (%), (windows, n) each."""
    onset = np.diff(np.vstack([seizure[:1], seizure]).astype(int), axis=0) == 1
    w = seizure.shape[0] // steps
    shape = (w, steps, seizure.shape[1])
    hours = steps * dt_s / 3600.0
    freq = onset[: w * steps].reshape(shape).sum(axis=1) / hours
    burden = 100.0 * seizure[: w * steps].reshape(shape).mean(axis=1)
    return freq, burden


def pooled_reduction(off: np.ndarray, on: np.ndarray) -> list[float]:
    """Per window, 100 (1 - on / off) of the cohort's total onsets (a few per patient each)."""
    return [float(100.0 * (1.0 - b.sum() / a.sum())) for a, b in zip(off, on, strict=True)]


def reduction(off: np.ndarray, on: np.ndarray) -> list[float | None]:
    """Median over patients of 100 (1 - on / off) per window; patients with off = 0 left out."""
    out = []
    for a, b in zip(off, on, strict=True):
        keep = a > 0
        out.append(float(np.median(100.0 * (1.0 - b[keep] / a[keep]))) if keep.any() else None)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=16)
    ap.add_argument("--duration-s", type=float, default=480.0)
    ap.add_argument("--window-s", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    dt_s = patient_models.make("epileptor", n_patients=1).dt_s
    steps = int(round(args.window_s / dt_s))
    common = (args.patients, args.seed, args.duration_s)
    off_freq, off_burden = per_window(run("off", *common)["seizure"], steps, dt_s)
    rows: dict[str, dict] = {}
    for effect, overrides in (("acute", {"chronic_x0_shift": 0.0}), ("acute+chronic", {})):
        for mode in ("continuous", "responsive"):
            r = run(mode, *common, **overrides)
            freq, burden = per_window(r["seizure"], steps, dt_s)
            rows[f"{mode} ({effect})"] = {
                "frequency_reduction_pct": pooled_reduction(off_freq, freq),
                "burden_reduction_pct": reduction(off_burden, burden),
                "seizure_free_patients": int(np.sum(freq[-1] == 0)),
                "time_stimulated_pct": float(100.0 * r["on"].mean()),
                "plasticity_end": float(np.mean(r["plasticity"])),
            }
    full = {k: v for k, v in rows.items() if "chronic" in k}
    early = [v["burden_reduction_pct"][0] for v in full.values()]
    late = [v["burden_reduction_pct"][-1] for v in full.values()]
    within = all(
        x is not None and EARLY_RANGE_PCT[0] <= x <= EARLY_RANGE_PCT[1] for x in early
    ) and all(x is not None and LATE_RANGE_PCT[0] <= x <= LATE_RANGE_PCT[1] for x in late)
    windows = [
        f"{k * args.window_s:.0f}-{(k + 1) * args.window_s:.0f} s" for k in range(len(off_freq))
    ]
    print(f"median reduction against no stimulation, {args.patients} patients; windows:", windows)
    for name, v in rows.items():
        f = " ".join(
            f"{x:5.0f}" if x is not None else "    -" for x in v["frequency_reduction_pct"]
        )
        b = " ".join(f"{x:5.0f}" if x is not None else "    -" for x in v["burden_reduction_pct"])
        print(f"{name:28s} frequency % {f} | burden % {b} | stim {v['time_stimulated_pct']:.0f} %")
    out = {
        "benchmark": "epileptor_calibration",
        "patients": args.patients,
        "seed": args.seed,
        "duration_s": args.duration_s,
        "windows": windows,
        "off_seizures_per_hour": [float(np.mean(x)) for x in off_freq],
        "off_burden_pct": [float(np.mean(x)) for x in off_burden],
        "controllers": rows,
        "early_range_pct": list(EARLY_RANGE_PCT),
        "late_range_pct": list(LATE_RANGE_PCT),
        "within_clinical_ranges": bool(within),
        "wall_s": round(time.perf_counter() - t0, 1),
        "machine": machine(),
        "date": today(),
        "commit": commit(),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
