"""A run's logged evaluation episodes (``episodes.mcap``'s ``/step`` messages) as arrays.

Numpy only: no optional dependency. One :class:`Episode` per (controller, patient, episode),
in the order the run logged them; step ``k`` of an episode is its ``k``-th logged control
period. Where the run logged the sensed LFP too (``/lfp``, ``outputs.log_lfp``, the
default), :attr:`Episode.lfp` holds it, every sample of every logged period
(docs/telemetry.md, docs/data.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuromod.detection import true_runs
from neuromod.telemetry import LFP_TOPIC, STEP_TOPIC, read_mcap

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
    detected: np.ndarray | None = None
    """(n,) bool: the device's seizure-detector flag (None where the run had no detector)."""
    lfp: np.ndarray | None = None
    """(channels, n * samples_per_period) the sensed LFP, the device's input: period ``k``'s
    samples are columns ``k * spp`` to ``(k + 1) * spp - 1`` (NaN: a dropout). None where the
    run logged no LFP (``outputs.log_lfp = false``, or a log written before ``/lfp``)."""
    lfp_rate_hz: float | None = None
    """The LFP's sample rate, Hz (None: no LFP)."""
    lfp_unit: str | None = None
    """The LFP's unit as logged: ``V``, ``mV``, ``uV``, or ``a.u.`` (a model's own units)."""

    @property
    def n_steps(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.applied_ma.shape[1])

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.controller, self.patient, self.episode)

    def detection_runs(self) -> list[tuple[int, int]]:
        """(first step, steps) of each run of the detector's flag, in order (none: [])."""
        if self.detected is None:
            return []
        starts, stops = true_runs(self.detected)
        return [(int(a), int(b - a)) for a, b in zip(starts, stops, strict=True)]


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
    lfps: dict[tuple[str, int, int], list[dict]] = {}
    try:
        for topic, m in read_mcap(mcap, topics=[STEP_TOPIC, LFP_TOPIC]):
            key = (str(m["controller"]), int(m["patient"]), int(m["episode"]))
            (groups if topic == STEP_TOPIC else lfps).setdefault(key, []).append(m)
    except (KeyError, TypeError, ValueError) as e:
        raise EpisodesError(f"{mcap}: a message is not a neuromod step or LFP ({e})") from None
    if not groups:
        raise EpisodesError(
            f"{mcap}: no logged evaluation steps (found no {STEP_TOPIC} messages: walker runs, "
            "and runs with outputs.log_patients = 0 or outputs.log_episodes = 0, log none)"
        )
    return [_episode(mcap, key, steps, lfps.get(key, [])) for key, steps in groups.items()]


def _episode(
    mcap: Path, key: tuple[str, int, int], steps: list[dict], lfp_messages: list[dict]
) -> Episode:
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

    lfp, rate, unit = _lfp(where, lfp_messages, len(steps), dt)
    if lfp is not None and lfp.shape[1] < len(steps) * round(dt * rate):
        # A killed run: its last step was logged and its LFP was not; keep what has both.
        keep = lfp.shape[1] // round(dt * rate)
        steps, t = steps[:keep], t[:keep]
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
        detected=np.array([bool(m.get("detected")) for m in steps])
        if any("detected" in m for m in steps)
        else None,
        lfp=lfp,
        lfp_rate_hz=rate,
        lfp_unit=unit,
    )


def _lfp(
    where: str, messages: list[dict], n_steps: int, dt: float
) -> tuple[np.ndarray | None, float | None, str | None]:
    """The episode's LFP laid on its clock from its ``/lfp`` messages: ``(lfp, rate, unit)``,
    or Nones where it has none. Each message's samples go at ``round(t_s * rate)``; what the
    messages leave uncovered is an error, except a short tail (a run killed mid-period),
    which is cut at the last whole period."""
    if not messages:
        return None, None, None
    try:
        rates = {float(m["rate_hz"]) for m in messages}
        units = {str(m["unit"]) for m in messages}
        chunks = [
            (float(m["t_s"]), np.array([[_nan(v) for v in ch] for ch in m["samples"]], float))
            for m in messages
        ]
    except (KeyError, TypeError, ValueError) as e:
        raise EpisodesError(f"{where}: an /lfp message is not a neuromod LFP ({e})") from None
    if len(rates) != 1 or len(units) != 1:
        raise EpisodesError(
            f"{where}: its LFP changes rate or unit mid-episode ({sorted(rates)}, {sorted(units)})"
        )
    (rate,), (unit,) = rates, units
    spp = dt * rate
    if not (rate > 0 and abs(spp - round(spp)) < 1e-6 and round(spp) >= 1):
        raise EpisodesError(
            f"{where}: its LFP at {rate:g} Hz is not a whole number of samples per "
            f"{dt:g} s control period"
        )
    widths = {c.shape[0] for _, c in chunks if c.ndim == 2}
    if len(widths) != 1 or any(c.ndim != 2 for _, c in chunks):
        raise EpisodesError(f"{where}: its LFP messages have varying channel counts")
    total = n_steps * round(spp)
    out = np.full((widths.pop(), total), np.nan)
    covered = np.zeros(total, dtype=bool)
    for t0, c in chunks:
        i = int(round(t0 * rate))
        j = min(i + c.shape[1], total)
        if i < 0 or i >= total:
            continue
        out[:, i:j] = c[:, : j - i]
        covered[i:j] = True
    end = int(np.argmin(covered)) if not covered.all() else total
    if not covered[end:].any() and end >= total - round(spp):
        return out[:, : end - end % round(spp)], rate, unit
    raise EpisodesError(
        f"{where}: its LFP does not cover its steps (first gap at sample {end} of {total})"
    )
