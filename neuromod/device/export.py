"""``neuromod export-controller``: a run's learned controller as a device artifact, checked
against the training stack on recorded episodes.

:func:`export_controller` rebuilds the run's held-out cohort exactly as its evaluation did
(the scenario the run wrote, the same calibration per patient), writes the artifact
(:func:`neuromod.device.controller.write_controller`), then :func:`record_episodes` runs the
training stack (the learned controller behind the env's shield) over evaluation episodes and
records what the device measured and what the stack commanded, and :func:`replay_recording`
feeds the same measurements to each patient's :class:`~neuromod.device.runtime.DeviceController`
loaded from the files. The largest difference and the hard-limit audit of the runtime's
commands go into the manifest (``verification``). This module needs the training stack
(torch, gymnasium); the artifact it writes does not.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from neuromod.device.artifact import MANIFEST_FILE
from neuromod.device.controller import (
    ExportError,
    load_controller,
    read_controller_manifest,
    write_controller,
    write_manifest,
)

EQUALITY_TOL_MA = 1e-9
"""The runtime's commands equal the training stack's within this (mA)."""


def _shield_wrapper(env: Any) -> Any:
    """The env's shield wrapper (the layer with ``shield`` and ``_initial``)."""
    from neuromod.envs.neuromod_env import _shield_wrapper as find

    try:
        return find(env)
    except ValueError:
        raise ExportError(
            "the env has no shield wrapper to take the limits' settings from"
        ) from None


def check_target(out: Path, overwrite: bool) -> None:
    """ExportError unless ``out`` can take the export: new, an empty directory, or (with
    ``overwrite``) an earlier export (a directory holding a ``manifest.json``)."""
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: not a directory")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ExportError(
                f"{out}: not empty (allowed: a new or empty directory, or --overwrite)"
            )
        if not (out / MANIFEST_FILE).is_file():
            raise ExportError(f"{out}: not an earlier export (no {MANIFEST_FILE}), not replaced")


def run_checkpoint(run_dir: Path, s: Any) -> Path:
    """The learned controller's checkpoint of a run: the one its summary names, else
    ``training/checkpoint.pt``."""
    summary = run_dir / "summary.json"
    if summary.is_file():
        try:
            data = json.loads(summary.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            data = {}
        entry = (data.get("controllers") or {}).get(s.learned_name) or {}
        ck = entry.get("checkpoint")
        if ck:
            p = Path(ck)
            return p if p.is_absolute() else run_dir / p
    p = run_dir / "training" / "checkpoint.pt"
    if p.is_file():
        return p
    raise ExportError(
        f"{run_dir}: no learned controller to export (summary.json names no checkpoint and "
        "there is no training/checkpoint.pt; give --checkpoint)"
    )


def record_episodes(
    env: Any, controller: Any, episodes: int, steps: int | None = None
) -> dict[str, np.ndarray]:
    """Run ``controller`` behind ``env``'s shield for ``episodes`` evaluation episodes (the
    evaluator's seeds), ``steps`` periods each (default: the episode), recording the device's
    inputs and the commands the patients received: ``z0`` (E, n) and ``lfp0`` (E, n, spp) at
    the reset, then per period ``z`` (E, T, n), ``lfp`` (E, T, n, spp) and ``applied``
    (E, T, n, C)."""
    from neuromod.runner.base import EVAL_SEED_BASE

    u = env.unwrapped
    loop = u.loop
    n, c, spp = int(u.num_envs), loop.limits.n_channels, loop.patients.samples_per_period
    T = int(u.max_steps if steps is None else min(steps, u.max_steps))
    rec = {
        "patient_ids": np.asarray(loop.ids, dtype=np.int64),
        "z0": np.empty((episodes, n)),
        "lfp0": np.empty((episodes, n, spp)),
        "z": np.empty((episodes, T, n)),
        "lfp": np.empty((episodes, T, n, spp)),
        "applied": np.empty((episodes, T, n, c)),
        "obs": np.empty((episodes, T, n, loop.obs_dim), np.float32),
    }
    for ep in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + ep)
        controller.reset(n)
        rec["z0"][ep] = loop.measured
        rec["lfp0"][ep] = loop.patients.lfp
        for t in range(T):
            rec["obs"][ep, t] = obs
            proposed = np.asarray(controller.act(obs), dtype=float).reshape(n, -1)
            obs, _, _, truncated, info = env.step(proposed)
            rec["applied"][ep, t] = info["applied_ma"]
            rec["z"][ep, t] = info["measured"]
            rec["lfp"][ep, t] = info["final_lfp"] if truncated[0] else loop.patients.lfp
    return rec


def replay_recording(art_dir: str | Path, rec: dict[str, np.ndarray]) -> dict[str, Any]:
    """Each recorded patient through its exported controller: the runtime's commands
    ``commands`` (E, T, n, C), their largest difference from the recorded ones
    (``max_abs_diff_ma``, per patient too) and the audit of the runtime's commands
    (:func:`safety.audit.count_violations`, from the safe default at each episode's start)."""
    from safety.audit import count_violations

    applied = rec["applied"]
    E, T, n, c = applied.shape
    commands = np.empty_like(applied)
    per_patient = []
    violations: dict[str, int] = {}
    limits = dt_s = None
    tops = np.full((n, c), np.inf)  # each patient's programmed top (inf: none)
    for k, pid in enumerate(rec["patient_ids"].tolist()):
        ctrl = load_controller(art_dir, patient=pid)
        limits, dt_s = ctrl.limits, ctrl.dt_s
        if ctrl.program is not None:
            tops[k] = ctrl.program[1]
        for ep in range(E):
            commands[ep, 0, k] = ctrl.reset(rec["z0"][ep, k], rec["lfp0"][ep, k])
            for t in range(1, T):
                commands[ep, t, k] = ctrl.step(rec["z"][ep, t - 1, k], rec["lfp"][ep, t - 1, k])
        d = np.abs(commands[:, :, k] - applied[:, :, k])
        per_patient.append(float(np.max(d)) if np.all(np.isfinite(d)) else float("inf"))
    safe = np.tile(np.asarray(limits.safe_default, float), (n, 1))
    for ep in range(E):
        prev = safe
        for t in range(T):
            audit = count_violations(limits, dt_s, prev, commands[ep, t], tops)
            for key, v in audit.items():
                violations[key] = violations.get(key, 0) + v
            prev = commands[ep, t]
    return {
        "commands": commands,
        "max_abs_diff_ma": max(per_patient),
        "max_abs_diff_ma_per_patient": per_patient,
        "violations": violations,
        "episodes": E,
        "periods": T,
        "patients": n,
    }


def export_controller(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    checkpoint: str | Path | None = None,
    verify_episodes: int = 1,
    verify_steps: int | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Export the run's learned controller for every held-out patient into ``out_dir`` and
    check it on ``verify_episodes`` recorded episodes (0: no check). Returns the manifest."""
    from neuromod.controllers.learned import LearnedController
    from neuromod.runner.build import make_env
    from neuromod.scenario import load_scenario

    run_dir, out = Path(run_dir), Path(out_dir)
    scen = run_dir / "scenario.toml"
    if not scen.is_file():
        raise ExportError(f"{scen}: no such file (allowed: a run directory a run wrote)")
    s = load_scenario(scen)
    if s.is_walker:
        raise ExportError(
            f"{scen}: a walker task; the device runtime is for neuromodulation scenarios"
        )
    ck = Path(checkpoint) if checkpoint is not None else run_checkpoint(run_dir, s)
    check_target(out, overwrite)
    ctrl = LearnedController.from_checkpoint(ck)
    # Written beside the target and moved there once complete: an earlier export is
    # replaced only by a finished, checked one, and a killed export leaves no half.
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.export-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    env = make_env(s, "eval")
    try:
        wrapper = _shield_wrapper(env)
        if np.dtype(wrapper._dtype) != np.float64:
            raise ExportError("the env's action dtype is not float64; export needs float64")
        shield = wrapper.shield
        loop = env.unwrapped.loop
        source = {
            "run_dir": str(run_dir.resolve()),
            "checkpoint": str(Path(ck).resolve()),
            "scenario": s.name,
            "env_id": s.env_id,
            "held_out_seed": int(s.held_out_seed),
        }
        write_controller(
            tmp,
            loop,
            ctrl,
            initial_ma=wrapper._initial,
            shield_method=shield.method,
            shield_fallback=shield.fallback,
            source=source,
        )
        manifest = read_controller_manifest(tmp)
        if verify_episodes > 0:
            rec = record_episodes(env, ctrl, verify_episodes, verify_steps)
            res = replay_recording(tmp, rec)
            manifest["verification"] = {
                "episodes": res["episodes"],
                "periods_per_episode": res["periods"],
                "patients": res["patients"],
                "max_abs_diff_ma": res["max_abs_diff_ma"],
                "tolerance_ma": EQUALITY_TOL_MA,
                "equal": bool(res["max_abs_diff_ma"] <= EQUALITY_TOL_MA),
                "hard_limit_violations": res["violations"]["total"],
            }
            write_manifest(tmp, manifest)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        env.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest
