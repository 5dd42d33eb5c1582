"""What logging the sensed LFP to ``episodes.mcap`` costs: ``RunRecorder.log_lfp`` (the
``/lfp`` topic, ``outputs.log_lfp``) beside the per-period ``log_step`` alone.

    python benchmarks/lfp_log.py [--model pavlides] [--patients 4] [--seconds 20] [--repeats 3]

Simulates an episode of the patient model (its own LFP rate and control period; no
stimulation), then logs every patient's steps to a fresh MCAP (Rerun off) two ways, each
timed from the first call until the file is closed:

- ``steps`` (the baseline, same run): one ``log_step`` per patient per period;
- ``steps_and_lfp``: the same plus one ``log_lfp`` per patient per period, as the runner does.

The second file is read back with ``neuromod.data.load_episodes`` and must hold every sample
exactly. Figures are the median of ``--repeats``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import patient_models  # noqa: E402
from benchmarks._common import commit, machine, today  # noqa: E402
from neuromod.data import load_episodes  # noqa: E402
from neuromod.telemetry import RunRecorder  # noqa: E402

COSTS = {"energy": 0.1, "side_effect": 0.0, "over_suppression": 0.0}


def simulate(model: str, patients: int, seconds: float, seed: int):
    m = patient_models.make(model, n_patients=patients, seed=seed)
    periods = round(seconds / m.dt_s)
    u = np.zeros((patients, m.n_channels))
    lfp = np.empty((periods, patients, m.samples_per_period))
    z = np.empty((periods, patients))
    for t in range(periods):
        z[t] = m.step(u)[:, 0]
        lfp[t] = m.lfp
    return lfp, z, float(m.lfp_rate_hz), float(m.dt_s), m.lfp_unit


def log(run_dir: Path, lfp, z, rate: float, dt: float, unit: str, with_lfp: bool) -> float:
    start = time.perf_counter()
    with RunRecorder(run_dir, rerun=False) as rec:
        for t in range(lfp.shape[0]):
            for p in range(lfp.shape[1]):
                rec.log_step(
                    "bench", p, 0, (t + 1) * dt, z[t, p], z[t, p], z[t, p],
                    [0.0], [0.0], COSTS, False, 0.0,
                )  # fmt: skip
                if with_lfp:
                    rec.log_lfp("bench", p, 0, t * dt, lfp[t, p], rate, unit)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="pavlides")
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    lfp, z, rate, dt, unit = simulate(a.model, a.patients, a.seconds, a.seed)
    periods, n, spp = lfp.shape
    times: dict[str, list[float]] = {"steps": [], "steps_and_lfp": []}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.repeats):
            for name in times:
                d = Path(tmp) / f"{name}_{r}"
                times[name].append(log(d, lfp, z, rate, dt, unit, name == "steps_and_lfp"))
                sizes[name] = (d / "episodes.mcap").stat().st_size
        for ep in load_episodes(Path(tmp) / "steps_and_lfp_0"):
            want = lfp[:, ep.patient].reshape(-1)
            assert np.array_equal(ep.lfp[0], want, equal_nan=True), "LFP not read back exactly"
    med = {k: statistics.median(v) for k, v in times.items()}
    samples = periods * n * spp
    result = {
        "benchmark": "lfp_log",
        "model": a.model,
        "patients": n,
        "periods": periods,
        "samples": samples,
        "lfp_rate_hz": rate,
        "seconds_median": med,
        "extra_us_per_log_lfp": 1e6 * (med["steps_and_lfp"] - med["steps"]) / (periods * n),
        "mcap_bytes": sizes,
        "extra_bytes_per_sample": (sizes["steps_and_lfp"] - sizes["steps"]) / samples,
        "time_ratio": med["steps_and_lfp"] / med["steps"],
        "repeats": a.repeats,
        "machine": machine(),
        "date": today(),
        "commit": commit(),
    }
    print(
        f"{a.model}: {n} patients x {periods} periods ({samples} samples at {rate:g} Hz): "
        f"steps {med['steps']:.3f} s, steps + LFP {med['steps_and_lfp']:.3f} s; MCAP "
        f"{sizes['steps'] / 1e3:.0f} kB -> {sizes['steps_and_lfp'] / 1e3:.0f} kB"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
