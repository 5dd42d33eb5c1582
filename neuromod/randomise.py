"""Domain randomisation of the training cohort (``[patients.randomise]``, docs/scenarios.md).

Each training patient ``k`` draws, once, when its env is built:

- for every parameter named in ``scale``, a multiplier, **log-uniform** in ``[lo, hi]``
  (uniform in ``log``, so ``[0.5, 2]`` makes halving as likely as doubling); it multiplies
  the patient's own drawn value (and ``patients.scale``'s factor, where the scenario has
  one), so the patient keeps its place in the cohort's spread and the whole spread widens;
- with ``snr_db``, an offset in dB, **uniform** in ``[lo, hi]``, added to the sensor's
  ``snr_db`` for that patient alone.

Every draw has its own generator, ``SeedSequence([seed, k], spawn_key=(TAG, crc32(name)))``:
the scenario's seed, the patient's id, this module's tag and the name drawn (``sensor.snr_db``
for the offset). The patient's own parameters and noise come from ``default_rng([seed, k])``
(and ``[seed, k, episode seed]`` after a seeded reset), which no spawn key reaches, so
turning randomisation on changes nothing else the patient draws; a draw depends on nothing
but its seed, patient, name and range, so adding a parameter to ``scale`` leaves the
others' draws alone, and a patient draws the same whether it trains alone or in a batch.

Only the training cohort is randomised (:func:`randomise_training_kwargs`, called by
``neuromod.runner.build.env_kwargs`` for the "train" role): the held-out patients are the
test, and they stay the cohort the scenario describes. The patient loop builds the
randomised patients before it calibrates the device and programs each patient, so both see
the randomised patient, as a clinic would program whichever patient it met.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

RANDOMISE_TAG = 0x52414E44
"""The spawn key's first word (ASCII "RAND"): the randomisation's streams, apart from every
stream a patient model draws."""
SNR_NAME = "sensor.snr_db"
"""The name the SNR offset's stream is keyed on (no patient parameter has a dot)."""


def draw_stream(seed: int, patient_id: int, name: str) -> np.random.Generator:
    """The generator of one draw: ``name`` for patient ``patient_id`` of seed ``seed``."""
    key = zlib.crc32(name.encode("utf-8"))
    ss = np.random.SeedSequence([int(seed), int(patient_id)], spawn_key=(RANDOMISE_TAG, key))
    return np.random.default_rng(ss)


def _field(cfg: Any, name: str) -> Any:
    return cfg.get(name) if isinstance(cfg, Mapping) else getattr(cfg, name, None)


def _check_range(path: str, lo: float, hi: float, positive: bool) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi and (lo > 0 or not positive)):
        allowed = "0 < lo <= hi, finite" if positive else "lo <= hi, finite"
        raise ValueError(f"{path}: [{lo}, {hi}] is not allowed (allowed: [lo, hi] with {allowed})")


def draw_randomisation(cfg: Any, seed: int, patient_ids: Sequence[int]) -> dict[str, Any]:
    """The draws for ``patient_ids`` (in that order) under ``cfg`` (the scenario's
    ``patients.randomise``, or a mapping with ``scale`` and ``snr_db``).

    Returns ``{"scale": {parameter: (n,) multipliers}, "snr_offset_db": (n,) dB or None}``;
    every value lies in its ``[lo, hi]``.
    """
    ids = [int(k) for k in patient_ids]
    scale: dict[str, np.ndarray] = {}
    for name, rng in sorted((_field(cfg, "scale") or {}).items()):
        lo, hi = (float(x) for x in rng)
        _check_range(f"patients.randomise.scale.{name}", lo, hi, positive=True)
        u = np.array([draw_stream(seed, k, name).random() for k in ids])
        m = np.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
        scale[name] = np.clip(m, lo, hi)  # (lo == hi gives lo exactly)
    snr = _field(cfg, "snr_db")
    offset = None
    if snr is not None:
        lo, hi = (float(x) for x in snr)
        _check_range("patients.randomise.snr_db", lo, hi, positive=False)
        u = np.array([draw_stream(seed, k, SNR_NAME).random() for k in ids])
        offset = np.clip(lo + u * (hi - lo), lo, hi)
    return {"scale": scale, "snr_offset_db": offset}


def training_patient_ids(s: Any) -> list[int]:
    """The training cohort's patient ids: ``0 .. n - 1``, ``n`` the training envs the
    learner is built with (``learner.config.num_envs``, else ``learner.n_envs``, else
    ``patients.train``)."""
    n = s.learner.config.get("num_envs", s.resolved().learner.n_envs)
    return list(range(int(n)))


def randomise_training_kwargs(kw: dict[str, Any], s: Any) -> dict[str, Any]:
    """Put the training cohort's draws into ``env_kwargs``' ``kw`` (in place; also
    returned): per-patient ``param_scale`` lists (times ``patients.scale``'s factor) in
    ``model_overrides`` and the per-patient ``snr_offset_db`` in ``sensor``. A no-op
    without ``patients.randomise``."""
    cfg = s.patients.randomise
    if cfg is None:
        return kw
    draws = draw_randomisation(cfg, s.seed, training_patient_ids(s))
    if draws["scale"]:
        base = {k: float(v) for k, v in s.patients.scale.items()}
        per_patient = {k: (base.get(k, 1.0) * v).tolist() for k, v in draws["scale"].items()}
        kw["model_overrides"] = {
            **kw.get("model_overrides", {}),
            "param_scale": {**base, **per_patient},
        }
    if draws["snr_offset_db"] is not None:
        kw["sensor"] = {**kw.get("sensor", {}), "snr_offset_db": draws["snr_offset_db"].tolist()}
    return kw
