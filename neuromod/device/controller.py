"""The whole controller as files a stimulator can load with numpy alone: the policy, the
estimator's identified models, the detector, the limits and the shield's settings.

An export directory holds:

- ``policy.npz``: the policy (:mod:`neuromod.device.artifact`), in float64 arithmetic;
- ``controller.npz`` (``np.savez``, no pickles): one row per patient of the evaluation
  cohort (``patient_ids``), the device side of :class:`neuromod.loop.PatientLoop` after its
  calibration: the level filter's constants ``level_const`` (F, Q, H, R as 11 numbers),
  ``level_B`` (2 x (1 + q)), its prior ``level_x0`` / ``level_P0``, gate (chi-square value;
  NaN for none) and ``level_max_rejections``; the same for the rhythm filter; the
  normalisers ``level_off`` and ``rhythm_off``; and, with a detector, its band-pass
  ``det_sos`` / ``det_zi_unit``, thresholds (``det_thresholds``; ``det_obs_thresholds``
  the observation's units, NaN where a threshold is not positive) and settings;
- ``manifest.json``: format and version, versions, the source run and checkpoint, the
  stimulation limits (every field), the shield's settings and the command before the first
  period, the control period, the observation layout, the sha256 of both files and every
  array's name, shape and dtype, and ``settings_sha256`` over the settings the runtime reads
  from the manifest; after :func:`neuromod.device.export.export_controller`'s check, its
  figures (``verification``).

:func:`load_controller` checks the format, the version, both files' checksums and the
settings' checksum, rebuilds the limits (so a changed limit fails their validation) and returns one patient's
:class:`~neuromod.device.runtime.DeviceController`. Loading imports numpy, the standard
library and ``safety``'s numpy-only modules; exporting reads a run, so it needs the
training stack (torch, gymnasium), imported when called.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from neuromod.burst import BURST
from neuromod.device.artifact import (
    CONTROLLER_FORMAT,
    CONTROLLER_FORMAT_VERSION,
    MANIFEST_FILE,
    POLICY_FILE,
    _sha256,
    _version,
    policy_arrays,
    policy_from_arrays,
    read_arrays,
    read_manifest,
)
from neuromod.device.runtime import DeviceController
from neuromod.memory import (
    MEMORY_DETECT_TAU_S,
    MEMORY_DETECTOR_NAMES,
    MEMORY_DOSE_TAU_S,
    MEMORY_NAMES,
    MEMORY_SINCE_CAP_S,
)
from safety.feasible import FEASIBLE_BOX

if TYPE_CHECKING:
    from neuromod.loop import PatientLoop

CONTROLLER_FILE = "controller.npz"
OBSERVATION_BASE = ("level", "level_sd", "rhythm_amplitude", "phase_cos", "phase_sin")
"""The observation's first entries; then ``applied_<c>`` per channel, ``biomarker_used``,
and with a detector ``detected``, ``detector_valid`` and one entry per feature."""


class ExportError(ValueError):
    """A run that cannot be exported as a device controller (one line, naming why)."""


def observation_names(
    n_channels: int,
    features: tuple[str, ...] | None,
    programmed: bool = False,
    memory: bool = False,
) -> list[str]:
    names = [*OBSERVATION_BASE, *(f"applied_{c}" for c in range(n_channels)), "biomarker_used"]
    if features is not None:
        names += ["detected", "detector_valid", *features]
    if programmed:
        names += [f"program_lower_ma_{c}" for c in range(n_channels)]
        names += [f"program_upper_ma_{c}" for c in range(n_channels)]
    if memory:
        names += list(MEMORY_NAMES) + ([] if features is None else list(MEMORY_DETECTOR_NAMES))
    return names


def _gate_value(gate: float | None) -> float:
    return float("nan") if gate is None else float(gate)


def controller_arrays(loop: PatientLoop) -> dict[str, np.ndarray]:
    """The device side of ``loop`` (calibrated) as the arrays of ``controller.npz``, read from
    the loop's own estimator and detector objects, so the export is what the loop runs."""
    est = loop.estimator
    lk, rk = est.level_kf, est.rhythm_kf
    if lk.k != 2 or lk._const2 is None:
        raise ExportError(
            f"the level filter has {lk.k} states; the device runtime runs ARX(2, q) "
            "(two-state) level filters"
        )
    if rk is None or rk._const2 is None:
        raise ExportError("the estimator has no rhythm filter; the device runtime needs one")
    est.reset()  # the episode's prior, as every loop.reset() sets it
    a: dict[str, np.ndarray] = {
        "patient_ids": np.asarray(loop.ids, dtype=np.int64),
        "samples_per_period": np.array(int(loop.patients.samples_per_period)),
        "dt_s": np.array(float(loop.dt_s)),
        "level_const": np.array(lk._const2, dtype=np.float64),
        "level_B": np.array(lk.B, dtype=np.float64),
        "level_x0": np.array(lk.x, dtype=np.float64),
        "level_P0": np.array(lk.P, dtype=np.float64),
        "level_gate": np.array(_gate_value(lk.gate)),
        "level_max_rejections": np.array(int(lk.max_rejections)),
        "rhythm_const": np.array(rk._const2, dtype=np.float64),
        "rhythm_x0": np.array(rk.x, dtype=np.float64),
        "rhythm_P0": np.array(rk.P, dtype=np.float64),
        "rhythm_gate": np.array(_gate_value(rk.gate)),
        "rhythm_max_rejections": np.array(int(rk.max_rejections)),
        "level_off": np.array(loop.level_off, dtype=np.float64),
        "rhythm_off": np.array(loop.rhythm_off, dtype=np.float64),
    }
    if loop.program is not None:  # each patient's programmed window (the shield's top)
        a["program_lower_ma"] = np.array(loop.program.lower_ma, dtype=np.float64)
        a["program_upper_ma"] = np.array(loop.program.upper_ma, dtype=np.float64)
    det = loop.detector
    if det is not None:
        a.update(
            {
                "det_sos": np.array(det.sos, dtype=np.float64),
                "det_zi_unit": np.array(det._zi_unit, dtype=np.float64),
                "det_features": np.array(det.feature_names),
                "det_thresholds": np.stack(
                    [np.asarray(det.thresholds[f], float) for f in det.feature_names], axis=1
                ),
                "det_obs_thresholds": np.array(loop._det_thresholds, dtype=np.float64),
                "det_rate_hz": np.array(float(det.rate_hz)),
                "det_window_samples": np.array(int(det.window_samples)),
                "det_hop_periods": np.array(int(det.hop_periods)),
                "det_consecutive": np.array(int(det.config.consecutive)),
                "det_rule": np.array(str(det.config.rule)),
            }
        )
    return a


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    os.replace(tmp, path)


def _meta(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: {"shape": list(v.shape), "dtype": v.dtype.str} for k, v in sorted(arrays.items())}


def write_controller(
    out_dir: str | Path,
    loop: PatientLoop,
    controller: Any,
    *,
    initial_ma: np.ndarray,
    shield_method: str,
    shield_fallback: str,
    source: dict[str, Any],
) -> Path:
    """Write the three files for ``loop``'s patients and the learned ``controller`` (a
    :class:`~neuromod.controllers.learned.LearnedController`) into ``out_dir`` (created)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pol = policy_arrays(controller)
    if str(pol["precision"]) != "float64":
        raise ExportError(
            "the controller evaluates in float32; the device runtime runs the float64 policy "
            "(LearnedController(precision='float64'), the default)"
        )
    ctl = controller_arrays(loop)
    obs_dim = int(pol["w0"].shape[0])
    if obs_dim != loop.obs_dim:
        raise ExportError(
            f"the policy takes {obs_dim} observations, the run's patients give {loop.obs_dim}"
        )
    _save_npz(out / POLICY_FILE, pol)
    _save_npz(out / CONTROLLER_FILE, ctl)
    det = loop.detector
    features = None if det is None else tuple(det.feature_names)
    manifest = {
        "format": CONTROLLER_FORMAT,
        "format_version": CONTROLLER_FORMAT_VERSION,
        "neuromod_version": _version("neuromod", "unknown"),
        "numpy_version": np.__version__,
        "source": dict(source),
        "dt_s": float(loop.dt_s),
        "samples_per_period": int(loop.patients.samples_per_period),
        "lfp_rate_hz": float(loop.patients.lfp_rate_hz),
        "patient_ids": [int(i) for i in loop.ids],
        "n_channels": int(loop.limits.n_channels),
        "limits": loop.limits.as_dict(),
        "shield": {
            "method": shield_method,
            "fallback": shield_fallback,
            "initial_ma": [float(v) for v in np.asarray(initial_ma, float)],
        },
        "observation": observation_names(
            loop.limits.n_channels, features, loop.program is not None, loop.memory
        ),
        "obs_dim": obs_dim,
        "policy": {
            "squash": str(pol["squash"]),
            "precision": str(pol["precision"]),
            "steps": pol["steps"].tolist(),
            "normalizer": "obs_mean" in pol,
        },
        "detector": None
        if det is None
        else {
            "features": list(features),
            "window_samples": int(det.window_samples),
            "hop_periods": int(det.hop_periods),
            "consecutive": int(det.config.consecutive),
            "rule": str(det.config.rule),
            "band_hz": list(det.config.band_hz),
        },
        "files": {
            POLICY_FILE: {"sha256": _sha256(out / POLICY_FILE)},
            CONTROLLER_FILE: {"sha256": _sha256(out / CONTROLLER_FILE)},
        },
        "arrays": {POLICY_FILE: _meta(pol), CONTROLLER_FILE: _meta(ctl)},
    }
    amap = getattr(controller, "action_map", None)
    if amap is not None and amap.get("kind") == FEASIBLE_BOX:
        manifest["action_map"] = {
            "kind": FEASIBLE_BOX,
            "n_channels": int(amap["n_channels"]),
            "centre": str(amap.get("centre", "hold")),
        }
    if amap is not None and amap.get("kind") == BURST:
        if det is None:
            raise ExportError("a burst policy needs the device's seizure detector")
        manifest["action_map"] = {
            "kind": BURST,
            "n_channels": int(amap["n_channels"]),
            "burst": dict(amap["burst"]),
            "detected_index": int(amap["detected_index"]),
        }
    if loop.program is not None:
        if amap is None:
            raise ExportError(
                "the patients are programmed but the policy acts in mA; train it on the "
                "programmed cohort (its actions are fractions of each window)"
            )
        manifest.setdefault("action_map", dict(amap))
        manifest["programming"] = {
            "patients": [loop.program.record(i) for i in range(loop.program.n)],
            "config": dict(loop.program.config),
        }
    if loop.memory:
        manifest["memory"] = {
            "dose_tau_s": list(MEMORY_DOSE_TAU_S),
            "detect_tau_s": MEMORY_DETECT_TAU_S,
            "since_cap_s": MEMORY_SINCE_CAP_S,
        }
    if manifest.get("action_map", {}).get("kind") not in (FEASIBLE_BOX, BURST) and not loop.memory:
        manifest["format_version"] = 1  # nothing a version-1 runtime cannot run
    manifest["settings_sha256"] = settings_sha256(manifest)
    write_manifest(out, manifest)
    return out


SETTINGS_KEYS = (
    "dt_s", "samples_per_period", "patient_ids", "n_channels", "limits", "shield",
    "observation", "obs_dim",
)  # fmt: skip
"""The manifest's entries the runtime reads: ``settings_sha256`` covers them, so an edited
limit or shield setting is refused at load like a damaged file."""
PROGRAM_KEYS = ("action_map", "memory")
"""Entries a programmed export adds, covered too where present (exports of cohorts
without programs, and those written before programs existed, have none)."""


def settings_sha256(manifest: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of the manifest's :data:`SETTINGS_KEYS` (and, where
    present, :data:`PROGRAM_KEYS`)."""
    import hashlib

    data = {k: manifest.get(k) for k in SETTINGS_KEYS}
    data.update({k: manifest[k] for k in PROGRAM_KEYS if k in manifest})
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    tmp = out / f".{MANIFEST_FILE}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, out / MANIFEST_FILE)


def read_controller_manifest(art_dir: str | Path) -> dict[str, Any]:
    """The controller's manifest, checked for its format, its version and its settings'
    checksum (one-line ValueError)."""
    manifest = read_manifest(art_dir, (CONTROLLER_FORMAT,))
    path = Path(art_dir) / MANIFEST_FILE
    if manifest.get("settings_sha256") != settings_sha256(manifest):
        raise ValueError(
            f"{path}: settings checksum mismatch (limits, shield, timing or observation "
            "layout changed after export): export the run again instead of editing them"
        )
    return manifest


def _memory_settings(manifest: dict[str, Any]) -> bool:
    """Whether the export's observation carries the memory, checked against the formulas
    this runtime computes (an export made with other horizons is refused in one line)."""
    m = manifest.get("memory")
    if m is None:
        return False
    ours = {
        "dose_tau_s": list(MEMORY_DOSE_TAU_S),
        "detect_tau_s": MEMORY_DETECT_TAU_S,
        "since_cap_s": MEMORY_SINCE_CAP_S,
    }
    if m != ours:
        raise ValueError(f"memory settings {m} differ from this runtime's {ours}")
    return True


def load_controller(art_dir: str | Path, patient: int | None = None) -> DeviceController:
    """Patient ``patient``'s (an id of ``patient_ids``; default the first) controller from an
    export directory, after checking the manifest and both files' sha256."""
    from safety.limits import StimulationLimits

    art_dir = Path(art_dir)
    manifest = read_controller_manifest(art_dir)
    pol = read_arrays(art_dir, manifest, POLICY_FILE, manifest["arrays"][POLICY_FILE])
    ctl = read_arrays(art_dir, manifest, CONTROLLER_FILE, manifest["arrays"][CONTROLLER_FILE])
    ids = [int(i) for i in ctl["patient_ids"]]
    pid = ids[0] if patient is None else int(patient)
    if pid not in ids:
        raise ValueError(f"patient {pid}: not in this export (patients: {ids})")
    row = ids.index(pid)
    per_patient = {
        "level_const", "level_B", "level_x0", "level_P0", "rhythm_const", "rhythm_x0",
        "rhythm_P0", "level_off", "rhythm_off", "det_thresholds", "det_obs_thresholds",
        "program_lower_ma", "program_upper_ma",
    }  # fmt: skip
    params = {k: (v[row] if k in per_patient else v) for k, v in ctl.items()}
    limits = StimulationLimits(**manifest["limits"])
    sh = manifest["shield"]
    ctrl = DeviceController(
        params,
        policy_from_arrays(pol),
        limits,
        dt_s=float(manifest["dt_s"]),
        initial_ma=np.asarray(sh["initial_ma"], float),
        shield_method=sh["method"],
        shield_fallback=sh["fallback"],
        action_map=manifest.get("action_map"),
        memory=_memory_settings(manifest),
    )
    ctrl.patient_id = pid
    ctrl.manifest = manifest
    return ctrl
