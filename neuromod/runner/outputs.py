"""The run directory and what is written into it: :class:`Run` (``scenario.toml`` and a
``summary.json`` kept up to date on disk), the recorder, the report, and the provenance the
summary carries (versions, machine, patient model and plugins)."""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from neuromod.runner.base import REFERENCE, SUMMARY_SCHEMA, RunError
from neuromod.scenario import Scenario


# ---- provenance -----------------------------------------------------------------------------
def patient_model_origin(s: Scenario) -> dict[str, Any]:
    """The model the run actually used: its name, module, class, distribution and version
    (``patient_models.origin``); walkers: the env id."""
    if s.is_walker:
        return {"spec": s.patients.model, "name": s.patients.model, "via": "walker task"}
    import patient_models

    return patient_models.origin(s.patients.model)


def plugin_origins(s: Scenario) -> dict[str, Any]:
    """Every outside controller the scenario names, with where it came from."""
    from neuromod.controllers import is_plugin, resolve_controller

    out = {}
    for name in s.controllers():
        if is_plugin(name):
            out[name] = resolve_controller(name)[1]
    return out


def versions() -> dict[str, str]:
    """Versions of what produced the numbers."""
    import importlib.metadata as md

    from neuromod import __version__

    out = {"neuromod": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "gymnasium", "torch", "mujoco"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def machine() -> str:
    """CPU model and core count, e.g. 'Intel(R) Xeon(R) Processor, 2 cores'."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


# ---- telemetry and report adapters ---------------------------------------------------------
class NullRecorder:
    """Stands in for :class:`neuromod.telemetry.RunRecorder` when outputs are off."""

    viewer_url = None

    def log_step(self, *a: Any, **k: Any) -> None:
        pass

    def log_episode(self, *a: Any, **k: Any) -> None:
        pass

    def log_lfp(self, *a: Any, **k: Any) -> None:
        pass

    def log_training(self, *a: Any, **k: Any) -> None:
        pass

    def log_programming(self, *a: Any, **k: Any) -> None:
        pass

    def close(self) -> None:
        pass


def open_recorder(s: Scenario, run_dir: Path, live: bool) -> Any:
    """The run's recorder (MCAP and Rerun as the scenario's outputs ask)."""
    if not (s.outputs.mcap or s.outputs.rerun or live):
        return NullRecorder()
    try:
        from neuromod.telemetry import RunRecorder
    except ImportError:
        return NullRecorder()
    origin = patient_model_origin(s)
    meta = {"scenario": s.name, "env_id": s.env_id}
    meta.update({f"patient_model.{k}": str(v) for k, v in origin.items() if v is not None})
    return RunRecorder(run_dir, rerun=s.outputs.rerun, live=live, metadata=meta)


def build_report(run_dir: Path) -> tuple[Path, Path]:
    """``neuromod.report.build_report(run_dir)``; RunError where the report package is absent."""
    try:
        from neuromod.report import build_report as _build
    except ImportError as e:
        raise RunError(f"the report needs neuromod.report, which is not available ({e})") from None
    html, md = _build(Path(run_dir))
    return Path(html), Path(md)


# ---- summary.json and the run directory ----------------------------------------------------
def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (a reader never sees half a file)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def default_run_dir(s: Scenario, root: Path | None = None) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = (root or Path("runs")) / f"{s.name}-{stamp}"
    p, i = base, 1
    while p.exists():
        p, i = base.with_name(f"{base.name}-{i}"), i + 1
    return p


class Run:
    """One run: its directory, its summary (kept up to date on disk) and its recorder."""

    def __init__(
        self, s: Scenario, run_dir: Path, live: bool = False, command: str = "run"
    ) -> None:
        self.s = s
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "scenario.toml").write_text(s.resolved().to_toml())
        self.summary_path = self.run_dir / "summary.json"
        self.t0 = time.perf_counter()
        self.summary: dict[str, Any] = {
            "schema": SUMMARY_SCHEMA,
            "command": command,
            "scenario": s.name,
            "seed": s.seed,
            "held_out_seed": s.held_out_seed if not s.is_walker else None,
            "env_id": s.env_id,
            "patient_model": patient_model_origin(s),
            "plugins": plugin_origins(s),
            "complete": False,
            "interrupted": False,
            "versions": versions(),
            "machine": machine(),
            "cost_names": [],
            "budgets": s.budget_map(),
            "control_period_s": None if s.is_walker else s.control_period_s(),
            "limits": None if s.is_walker else s.resolved().limits,
            "neuromod_version": versions()["neuromod"],
            "confidence_interval": "95 % Student-t across held-out patients",
            "reference": REFERENCE if not s.is_walker else None,
            "n_patients": s.patients.held_out,
            "episodes_per_patient": s.evaluation.episodes,
            "controllers": {},
            "training": None,
            "timing": {"started": _dt.datetime.now().isoformat(timespec="seconds")},
        }
        self.recorder = open_recorder(s, self.run_dir, live)
        self.save()

    def save(self) -> None:
        self.summary["timing"]["wall_s"] = round(time.perf_counter() - self.t0, 3)
        write_json(self.summary_path, _clean(self.summary))

    def close(self) -> None:
        self.recorder.close()
