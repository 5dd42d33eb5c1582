"""Logging a run's LFP to Rerun: columns (``RerunView.add_lfp``, ``send_columns``) against
one ``rr.log`` per sample.

    python benchmarks/rerun_log.py [--model pavlides] [--patients 8] [--seconds 10] [--repeats 3]

Simulates an episode of the patient model (its own LFP rate and control period; no
stimulation) and logs every patient's sensed LFP to a fresh ``.rrd`` three ways, each timed
from the first call until the file is complete (flushed and closed):

- ``per_sample`` (the baseline, in the same run): ``set_time`` and ``rr.log(Scalars)`` for
  every sample, as a per-sample logger does;
- ``columns_per_period``: ``RerunView.add_lfp`` once per patient per control period (as a
  loop that senses a period at a time would call it), flushed every 0.5 s of episode time;
- ``columns_per_episode``: one ``add_lfp`` per patient with the whole episode.

Every file is read back (``rerun.chunk.RrdReader``) and must hold every sample. The figures
are the median of ``--repeats``; the last line is one JSON object.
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

import rerun as rr  # noqa: E402

import patient_models  # noqa: E402
from benchmarks._common import commit, machine, today  # noqa: E402
from neuromod.telemetry.rerun_view import RerunView  # noqa: E402


def simulate(model: str, patients: int, seconds: float, seed: int) -> tuple[np.ndarray, float]:
    """The sensed LFP, (periods, patients, samples_per_period), and its rate."""
    m = patient_models.make(model, n_patients=patients, seed=seed)
    periods = round(seconds / m.dt_s)
    u = np.zeros((patients, m.n_channels))
    lfp = np.empty((periods, patients, m.samples_per_period))
    for t in range(periods):
        m.step(u)
        lfp[t] = m.lfp
    return lfp, float(m.lfp_rate_hz)


def per_sample(path: Path, lfp: np.ndarray, rate: float) -> None:
    rec = rr.RecordingStream("neuromod-bench")
    rec.save(str(path))
    periods, n, spp = lfp.shape
    for p in range(n):
        rec.log(f"/bench/lfp/patient_{p}", rr.SeriesLines(names=["lfp"]), static=True)
    for t in range(periods):
        for p in range(n):
            entity = f"/bench/lfp/patient_{p}"
            for i in range(spp):
                rec.set_time("time", duration=(t * spp + i) / rate)
                rec.log(entity, rr.Scalars(lfp[t, p, i]))
    rec.flush(timeout_sec=60.0)
    rec.disconnect()


def columns_per_period(path: Path, lfp: np.ndarray, rate: float) -> None:
    view = RerunView(path)
    periods, n, spp = lfp.shape
    every = max(round(0.5 * rate / spp), 1)  # a flush per 0.5 s of episode time
    for t in range(periods):
        for p in range(n):
            view.add_lfp("bench", p, 0, t * spp / rate, lfp[t, p], rate)
        if (t + 1) % every == 0:
            view.flush()
    view.close()


def columns_per_episode(path: Path, lfp: np.ndarray, rate: float) -> None:
    view = RerunView(path)
    for p in range(lfp.shape[1]):
        view.add_lfp("bench", p, 0, 0.0, lfp[:, p].ravel(), rate)
    view.close()


def samples_in(path: Path, n: int) -> list[int]:
    from rerun.chunk import RrdReader

    rows = [0] * n
    for ch in RrdReader(str(path)).stream():
        if not ch.is_static and "/lfp/patient_" in ch.entity_path:
            rows[int(ch.entity_path.rsplit("_", 1)[1])] += ch.num_rows
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="pavlides")
    ap.add_argument("--patients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    lfp, rate = simulate(args.model, args.patients, args.seconds, args.seed)
    periods, n, spp = lfp.shape
    total = periods * n * spp
    paths = {
        "per_sample": per_sample,
        "columns_per_period": columns_per_period,
        "columns_per_episode": columns_per_episode,
    }
    times: dict[str, list[float]] = {k: [] for k in paths}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for name, fn in paths.items():
                path = Path(tmp) / f"{name}_{r}.rrd"
                t0 = time.perf_counter()
                fn(path, lfp, rate)
                times[name].append(time.perf_counter() - t0)
                got = samples_in(path, n)
                if got != [periods * spp] * n:
                    raise SystemExit(f"{name}: {got} samples per patient, not {periods * spp}")
                sizes[name] = path.stat().st_size
    med = {k: statistics.median(v) for k, v in times.items()}
    for name in paths:
        print(
            f"{name:20s} {med[name]:8.3f} s  {1e6 * med[name] / total:7.2f} us/sample  "
            f"x{med['per_sample'] / med[name]:6.1f}  {sizes[name] / 2**20:6.2f} MiB"
        )
    out = {
        "benchmark": "rerun_log",
        "date": today(),
        "machine": machine(),
        "commit": commit(),
        "rerun_sdk": rr.__version__,
        "model": args.model,
        "patients": n,
        "seconds": args.seconds,
        "lfp_rate_hz": rate,
        "samples_per_period": spp,
        "samples": total,
        "repeats": args.repeats,
        "seconds_median": {k: round(v, 4) for k, v in med.items()},
        "us_per_sample": {k: round(1e6 * v / total, 3) for k, v in med.items()},
        "speedup_vs_per_sample": {
            k: round(med["per_sample"] / v, 1) for k, v in med.items() if k != "per_sample"
        },
        "rrd_bytes": sizes,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
