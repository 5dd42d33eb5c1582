"""A run's logged evaluation episodes (``episodes.mcap``'s ``/step`` messages) as arrays.

Numpy only: no optional dependency. One :class:`Episode` per (controller, patient, episode),
in the order the run logged them; step ``k`` of an episode is its ``k``-th logged control
period. What is logged is the per-period biomarker, not the raw LFP (docs/telemetry.md):
an export holds that and nothing more (docs/data.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuromod.telemetry import STEP_TOPIC, read_mcap

MCAP_NAME = "episodes.mcap"


class EpisodesError(ValueError):
    """A run directory whose log holds no usable evaluation steps; the message is one line
    naming the file, what is missing and what was found."""


@dataclass(frozen=True)
class Episode:
    """One logged evaluation episode of one controller on one patient.

    Arrays have one row per control period (``n`` of them); amplitudes one column per
    stimulation channel (``c``). NaN where the log has null (a dropped-out measurement, a
    non-finite proposal).
    """

    controller: str
    patient: int
    episode: int
    dt_s: float
    """The control period, s (from the logged ``t_s``)."""
    t_s: np.ndarray
    """(n,) time since the episode began, s, as logged (the runner logs the end of each
    period: ``(k + 1) * dt_s``)."""
    measured: np.ndarray
    """(n,) the measured biomarker z, normalized to the untreated level (NaN: dropout)."""
    estimate: np.ndarray
    """(n,) the device's estimate of the biomarker, same units."""
    biomarker_true: np.ndarray
    """(n,) ground truth, same units (scoring only, never seen by the device)."""
    proposed_ma: np.ndarray
    """(n, c) the controller's command u, mA."""
    applied_ma: np.ndarray
    """(n, c) what the patient received (the shield's u*), mA."""
    intervened: np.ndarray
    """(n,) bool: the shield changed the command."""
    distance_ma: np.ndarray
    """(n,) |u* - u|, mA (NaN: a non-finite proposal)."""
    fallback: tuple[str | None, ...]
    """(n,) why the shield fell back, else None."""
    reasons: tuple[tuple[str, ...], ...]
    """(n,) every reason the command departed from the proposal (empty where the log has
    none, including logs written before the field existed)."""

    @property
    def n_steps(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.applied_ma.shape[1])

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.controller, self.patient, self.episode)


def _nan(v: object) -> float:
    return float("nan") if v is None else float(v)  # type: ignore[arg-type]


def load_episodes(run_dir: str | Path) -> list[Episode]:
    """Every logged evaluation episode of the run in ``run_dir`` (or of an ``episodes.mcap``
    given directly), in log order. A killed run's file is read up to its cut; its last
    episode may be short. Raises :class:`EpisodesError` (one line) where there is no file
    or no ``/step`` message in it, or an episode's steps cannot be laid on one time base."""
    path = Path(run_dir)
    mcap = path if path.suffix == ".mcap" else path / MCAP_NAME
    if not mcap.is_file():
        raise EpisodesError(f"{mcap}: no such file (allowed: a run directory with its telemetry)")
    groups: dict[tuple[str, int, int], list[dict]] = {}
    try:
        for _topic, m in read_mcap(mcap, topics=[STEP_TOPIC]):
            key = (str(m["controller"]), int(m["patient"]), int(m["episode"]))
            groups.setdefault(key, []).append(m)
    except (KeyError, TypeError, ValueError) as e:
        raise EpisodesError(f"{mcap}: a /step message is not a neuromod step ({e})") from None
    if not groups:
        raise EpisodesError(
            f"{mcap}: no logged evaluation steps (found no {STEP_TOPIC} messages: walker runs, "
            "and runs with outputs.log_patients = 0 or outputs.log_episodes = 0, log none)"
        )
    return [_episode(mcap, key, steps) for key, steps in groups.items()]


def _episode(mcap: Path, key: tuple[str, int, int], steps: list[dict]) -> Episode:
    controller, patient, episode = key
    where = f"{mcap}: controller {controller!r}, patient {patient}, episode {episode}"
    steps = sorted(steps, key=lambda m: int(m.get("step", 0)))
    index = [int(m.get("step", i)) for i, m in enumerate(steps)]
    if index != list(range(len(steps))):
        raise EpisodesError(f"{where}: its steps are not 0, 1, 2, ... (found {index[:8]}...)")
    t = np.array([float(m["t_s"]) for m in steps])
    if len(t) >= 2:
        d = np.diff(t)
        dt = float(np.median(d))
        if not (dt > 0 and np.allclose(d, dt, rtol=1e-6, atol=1e-9)):
            raise EpisodesError(f"{where}: its steps are not evenly spaced in t_s")
    elif t[0] > 0:
        dt = float(t[0])  # the runner logs the end of the first period
    else:
        raise EpisodesError(f"{where}: one step at t_s = 0, so its control period is unknown")
    widths = {len(m.get("applied_ma") or []) for m in steps}
    widths |= {len(m.get("proposed_ma") or []) for m in steps}
    if len(widths) != 1 or 0 in widths:
        raise EpisodesError(f"{where}: amplitudes of varying width {sorted(widths)}")

    def col(name: str) -> np.ndarray:
        return np.array([_nan(m.get(name)) for m in steps], dtype=float)

    def amps(name: str) -> np.ndarray:
        return np.array([[_nan(v) for v in m[name]] for m in steps], dtype=float)

    return Episode(
        controller=controller,
        patient=patient,
        episode=episode,
        dt_s=dt,
        t_s=t,
        measured=col("measured"),
        estimate=col("estimate"),
        biomarker_true=col("biomarker_true"),
        proposed_ma=amps("proposed_ma"),
        applied_ma=amps("applied_ma"),
        intervened=np.array([bool(m.get("intervened")) for m in steps]),
        distance_ma=col("distance_ma"),
        fallback=tuple(m.get("fallback") or None for m in steps),
        reasons=tuple(tuple(str(r) for r in m.get("reasons") or ()) for m in steps),
    )
