"""Read a recorded LFP (and the stimulation delivered with it) into a plain :class:`Recording`.

Two formats (docs/data.md has the conventions in full):

- iEEG-BIDS (Holdgraf et al. 2019), read with mne-bids' ``read_raw_bids``: LFP channels are
  those of BIDS type ``SEEG``, ``ECOG`` or ``DBS`` in ``channels.tsv``; a stimulation
  amplitude channel is one named ``stimulation_amplitude`` / ``stim_amplitude`` (optionally
  with a suffix, e.g. ``stimulation_amplitude_L``) or whose ``channels.tsv`` description says
  "stimulation amplitude"; stimulation events are ``events.tsv`` rows whose ``trial_type`` is
  ``stimulation`` (or starts with ``stimulation/``), amplitude in an ``amplitude_ma`` column.
- NWB (Rübel et al. 2022), read with pynwb: the LFP is an ``ElectricalSeries`` in
  ``processing['ecephys']`` (an ``LFP`` container) or in ``acquisition``; stimulation is a
  ``TimeSeries`` named like the BIDS channel above, in a current unit (A, mA, uA), anywhere in
  the file, and/or a ``TimeIntervals`` table ``stimulation`` (optional ``amplitude_ma``).

Units: LFP samples in volts (SI, as MNE and NWB give them) for voltage channels; a channel
named explicitly that is not a voltage keeps its own unit (``Recording.lfp_units``).
Stimulation amplitudes in mA. Times in seconds on the recording's clock.

Every problem with a recording is a :class:`RecordingError` (a ValueError) whose message is
one line naming the file, what is missing and what was found.
"""

from __future__ import annotations

import csv
import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from neuromod.data._extra import require

LFP_TYPES = ("seeg", "ecog", "dbs")
"""MNE channel types (BIDS ``SEEG``, ``ECOG``, ``DBS``) read as LFP."""
STIM_NAME = re.compile(r"^stim(ulation)?[_\- ]?amp(litude)?([_\-. \[].*)?$", re.IGNORECASE)
"""A channel (BIDS) or TimeSeries (NWB) with a name like this is a stimulation amplitude."""
STIM_DESCRIPTION = "stimulation amplitude"
"""... as is a BIDS channel whose channels.tsv description contains this (any case)."""
STIM_TRIAL_TYPE = "stimulation"
"""BIDS events with this trial_type (or ``stimulation/...``) are stimulation events."""
STIM_INTERVALS = "stimulation"
"""The NWB TimeIntervals table of stimulation events."""
AMPLITUDE_COLUMN = "amplitude_ma"
"""The events.tsv column / TimeIntervals column with an event's amplitude, mA."""
BIDS_DATA_EXTENSIONS = (".vhdr", ".edf", ".bdf", ".set")
TO_MA = {
    "a": 1e3,
    "ampere": 1e3,
    "amperes": 1e3,
    "ma": 1.0,
    "milliampere": 1.0,
    "milliamperes": 1.0,
    "ua": 1e-3,
    "\u00b5a": 1e-3,  # micro sign
    "\u03bca": 1e-3,  # Greek mu
    "microampere": 1e-3,
    "microamperes": 1e-3,
}
"""Current units (lower case) and their factor to mA."""
UNKNOWN_UNITS = ("", "n/a", "na", "arbitrary", "a.u.", "au")
VOLTAGE_UNITS = ("V", "mV", "uV", "µV", "μV", "nV")
"""Units a data file may store a voltage in (MNE scales these to volts on reading)."""
"""A BIDS stimulation channel with one of these units is taken to be in mA."""


class RecordingError(ValueError):
    """A recording that cannot be read or lacks what was asked for (one line: the file, what
    is missing, what was found)."""


@dataclass(frozen=True)
class StimEvent:
    """A stimulation event: from BIDS events.tsv or an NWB ``stimulation`` TimeIntervals."""

    onset_s: float
    """On the recording's clock (BIDS: seconds from the first sample; NWB: the file's)."""
    duration_s: float
    amplitude_ma: float
    """NaN where the event does not give one."""
    description: str


@dataclass(frozen=True, eq=False)
class Recording:
    """An LFP recording and the stimulation delivered with it, as plain arrays."""

    source: str
    """The file (or BIDS recording) it was read from."""
    format: str
    """``"bids"`` or ``"nwb"``."""
    lfp: np.ndarray
    """(n_channels, n_times) float64. Volts for voltage channels (see ``lfp_units``)."""
    sfreq: float
    """LFP sampling rate, Hz."""
    ch_names: tuple[str, ...]
    ch_types: tuple[str, ...]
    """Lower case: ``seeg``, ``ecog``, ``dbs`` (BIDS), the NWB electrodes table's ``type``
    column (else ``ecephys``), or the type of a channel named explicitly (e.g. ``misc``)."""
    lfp_units: tuple[str, ...]
    """Per LFP channel: ``V`` for voltages (the samples are in volts), else the unit the file
    gives (``n/a`` where it gives none)."""
    start_s: float = 0.0
    """Time of the first LFP sample on the recording's clock, s (BIDS: 0)."""
    stim_ma: np.ndarray | None = None
    """(n_stim, n_stim_times) stimulation amplitude, mA; None without a stimulation channel."""
    stim_names: tuple[str, ...] = ()
    stim_times_s: np.ndarray | None = None
    """(n_stim_times,) sample times of ``stim_ma`` on the recording's clock, s."""
    stim_events: tuple[StimEvent, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)
    """What the reader knows besides: BIDS entities, the NWB series' names, ..."""

    @property
    def n_times(self) -> int:
        return int(self.lfp.shape[1])

    @property
    def duration_s(self) -> float:
        return self.n_times / self.sfreq

    @property
    def times_s(self) -> np.ndarray:
        """(n_times,) LFP sample times on the recording's clock, s."""
        return self.start_s + np.arange(self.n_times) / self.sfreq

    @property
    def has_stimulation(self) -> bool:
        return self.stim_ma is not None or bool(self.stim_events)

    def stimulation_ma(self, times_s: np.ndarray | None = None) -> np.ndarray:
        """Stimulation amplitude, mA, at ``times_s`` (default: the LFP's sample times),
        shape (n_stim, len(times_s)): the stimulation channel held from each of its samples
        to the next (NaN before its first); without a channel, one row from the events (their
        amplitude inside each event, NaN where an event has none, 0 outside). Raises
        ValueError for a recording without stimulation."""
        t = self.times_s if times_s is None else np.asarray(times_s, dtype=float)
        if self.stim_ma is not None and self.stim_times_s is not None:
            i = np.searchsorted(self.stim_times_s, t, side="right") - 1
            out = self.stim_ma[:, np.clip(i, 0, None)].astype(float)
            out[:, i < 0] = np.nan
            return out
        if not self.stim_events:
            raise ValueError(f"{self.source}: no stimulation channel or events")
        row = np.zeros(t.shape)
        for ev in self.stim_events:
            row[(t >= ev.onset_s) & (t < ev.onset_s + ev.duration_s)] = ev.amplitude_ma
        return row[None, :]


# ---- dispatch --------------------------------------------------------------------------------
def read_recording(
    path: Any,
    *,
    lfp_channels: Sequence[str] | None = None,
    stim_channel: str | Sequence[str] | None = None,
    require_stim: bool = False,
    **options: Any,
) -> Recording:
    """Read ``path``: an ``.nwb`` file (:func:`read_nwb`), or a BIDS root, a folder or file
    inside one, or an ``mne_bids.BIDSPath`` (:func:`read_bids`). ``options`` go to that
    reader (BIDS: ``subject``, ``session``, ``task``, ``run``, ``acquisition``; NWB:
    ``lfp_series``)."""
    common = dict(lfp_channels=lfp_channels, stim_channel=stim_channel, require_stim=require_stim)
    if type(path).__name__ == "BIDSPath":
        return read_bids(path, **common, **options)
    p = Path(path)
    if p.suffix.lower() == ".nwb":
        return read_nwb(p, **common, **options)
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if _bids_root(p) is not None:
        return read_bids(p, **common, **options)
    raise RecordingError(
        f"{p}: not a recording (allowed: an .nwb file, a BIDS root or a file inside one; "
        f"found a {'directory' if p.is_dir() else 'file'} with no dataset_description.json "
        "in it or above it)"
    )


def _bids_root(p: Path) -> Path | None:
    """The BIDS root ``p`` is or lies in (the nearest folder with dataset_description.json)."""
    p = p.resolve()
    for d in [p, *p.parents] if p.is_dir() else list(p.parents):
        if (d / "dataset_description.json").is_file():
            return d
    return None


def _names(items: Sequence[str], limit: int = 12) -> str:
    items = list(items)
    if not items:
        return "none"
    more = f", ... ({len(items)} in all)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _as_list(value: str | Sequence[str] | None) -> list[str] | None:
    if value is None:
        return None
    return [value] if isinstance(value, str) else [str(v) for v in value]


def _require_channels(
    wanted: list[str], names: Sequence[str], where: str, found: str, within: str = ""
) -> None:
    """A RecordingError naming the first of ``wanted`` not among ``names`` (found: ...)."""
    missing = [c for c in wanted if c not in names]
    if missing:
        raise RecordingError(f"{where}: no channel {missing[0]!r}{within} (found: {found})")


def _to_ma(unit: str, where: str, name: str) -> float:
    """The factor from ``unit`` to mA, or a RecordingError naming the channel."""
    u = (unit or "").strip()
    if u.lower() in TO_MA:
        return TO_MA[u.lower()]
    raise RecordingError(
        f"{where}: stimulation channel {name!r} is in {u or 'no unit'}, not a current "
        "(allowed: A, mA, uA)"
    )


# ---- BIDS ------------------------------------------------------------------------------------
def read_bids(
    source: Any,
    *,
    subject: str | None = None,
    session: str | None = None,
    task: str | None = None,
    run: str | int | None = None,
    acquisition: str | None = None,
    lfp_channels: Sequence[str] | None = None,
    stim_channel: str | Sequence[str] | None = None,
    require_stim: bool = False,
) -> Recording:
    """Read one iEEG-BIDS recording with mne-bids.

    ``source``: an ``mne_bids.BIDSPath``, a BIDS root, a folder inside one (``sub-01/``) or
    a file inside one (the recording, e.g. ``..._ieeg.vhdr``, or one of its sidecars). The
    entity arguments narrow the search; it must find exactly one iEEG recording.
    ``lfp_channels`` names the LFP channels (default: every SEEG/ECOG/DBS channel);
    ``stim_channel`` one or more stimulation amplitude channels (default: by the naming
    convention, see the module docstring); ``require_stim``: a recording without stimulation
    (channel or events) is an error.
    """
    mne, mne_bids = require("reading iEEG-BIDS", "mne", "mne_bids")
    bp = _find_bids(mne_bids, source, subject, session, task, run, acquisition)
    where = str(bp.fpath)
    if bp.extension == ".nwb":
        return read_nwb(
            bp.fpath,
            lfp_channels=lfp_channels,
            stim_channel=stim_channel,
            require_stim=require_stim,
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = mne_bids.read_raw_bids(bp, verbose="error")
    except (OSError, ValueError, RuntimeError, KeyError, IndexError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise RecordingError(f"{where}: cannot be read as iEEG-BIDS ({first})") from None
    names = list(raw.ch_names)
    types = list(raw.get_channel_types())
    tsv = _read_tsv(bp.copy().update(suffix="channels", extension=".tsv").fpath)
    units = {r.get("name", ""): r.get("units", "") for r in tsv}
    descriptions = {r.get("name", ""): r.get("description", "") for r in tsv}
    found = _names([f"{n} ({t.upper()})" for n, t in zip(names, types, strict=True)])

    stim = _as_list(stim_channel)
    if stim is not None:
        _require_channels(stim, names, where, found)
    else:
        stim = [
            n
            for n, t in zip(names, types, strict=True)
            if t not in LFP_TYPES
            and (STIM_NAME.match(n) or STIM_DESCRIPTION in descriptions.get(n, "").lower())
        ]

    lfp = _as_list(lfp_channels)
    if lfp is not None:
        _require_channels(lfp, names, where, found)
    else:
        lfp = [n for n, t in zip(names, types, strict=True) if t in LFP_TYPES and n not in stim]
        if not lfp:
            raise RecordingError(
                f"{where}: no LFP channel (allowed: channels of type SEEG, ECOG or DBS in "
                f"channels.tsv, or lfp_channels=[...]; found: {found})"
            )

    fiff_v = mne.io.constants.FIFF.FIFF_UNIT_V
    chs = {c["ch_name"]: c for c in raw.info["chs"]}
    # The unit the data file stored each channel in. mne-bids sets a channel typed SEEG,
    # ECOG or DBS in channels.tsv to volts without rescaling it, so a channel stored
    # unscaled (a model's own units, channels.tsv "n/a") is not a voltage whatever MNE says.
    stored = getattr(raw, "_orig_units", None) or {}

    def lfp_unit(n: str) -> str:
        tsv = (units.get(n) or "n/a").strip() or "n/a"
        if chs[n]["unit"] != fiff_v:
            return tsv
        if str(stored.get(n, "V")).strip() not in VOLTAGE_UNITS and tsv not in VOLTAGE_UNITS:
            return tsv
        return "V"

    lfp_units = tuple(lfp_unit(n) for n in lfp)
    data = raw.get_data(picks=lfp).astype(float)

    stim_ma = stim_times = None
    if stim:
        rows = []
        for n in stim:
            unit = (units.get(n) or "").strip()
            if chs[n]["unit"] == fiff_v:
                _to_ma(unit or "V", where, n)  # a voltage: always an error
            factor = 1.0 if unit.lower() in UNKNOWN_UNITS else _to_ma(unit, where, n)
            rows.append(raw.get_data(picks=[n])[0].astype(float) * factor)
        stim_ma = np.vstack(rows)
        stim_times = np.arange(raw.n_times) / float(raw.info["sfreq"])

    events_path = bp.copy().update(suffix="events", extension=".tsv").fpath
    events = tuple(
        StimEvent(
            onset_s=_float(r.get("onset")),
            duration_s=_float(r.get("duration"), 0.0),
            amplitude_ma=_float(r.get(AMPLITUDE_COLUMN)),
            description=r.get("trial_type", ""),
        )
        for r in _read_tsv(events_path)
        if _is_stim_event(r.get("trial_type", ""))
    )
    if require_stim and stim_ma is None and not events:
        kinds = sorted({r.get("trial_type", "n/a") for r in _read_tsv(events_path)})
        raise RecordingError(
            f"{where}: no stimulation (required: a channel named stimulation_amplitude or "
            f"described as '{STIM_DESCRIPTION}', or events with trial_type "
            f"'{STIM_TRIAL_TYPE}'; found channels: {found}; event types: {_names(kinds)})"
        )
    all_types = dict(zip(names, types, strict=True))
    return Recording(
        source=where,
        format="bids",
        lfp=data,
        sfreq=float(raw.info["sfreq"]),
        ch_names=tuple(lfp),
        ch_types=tuple(all_types[n] for n in lfp),
        lfp_units=lfp_units,
        start_s=0.0,
        stim_ma=stim_ma,
        stim_names=tuple(stim),
        stim_times_s=stim_times,
        stim_events=events,
        info={
            "root": str(bp.root),
            "subject": bp.subject,
            "session": bp.session,
            "task": bp.task,
            "run": bp.run,
            "acquisition": bp.acquisition,
        },
    )


def _is_stim_event(trial_type: str) -> bool:
    t = (trial_type or "").strip().lower()
    return t == STIM_TRIAL_TYPE or t.startswith(STIM_TRIAL_TYPE + "/")


def _float(value: Any, default: float = float("nan")) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return default
    return v if math.isfinite(v) else default


def _read_tsv(path: Any) -> list[dict[str, str]]:
    """A BIDS TSV file's rows (none where there is no such file)."""
    p = Path(path)
    if not p.is_file():
        return []
    with p.open(encoding="utf-8-sig", newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def _find_bids(mne_bids, source, subject, session, task, run, acquisition):
    """The one iEEG recording that ``source`` and the entities name, as a BIDSPath."""
    if type(source).__name__ == "BIDSPath":
        if source.root is None:
            raise RecordingError(f"{source}: a BIDSPath without a root")
        root, entities = (
            Path(source.root),
            {
                "subject": source.subject,
                "session": source.session,
                "task": source.task,
                "run": source.run,
                "acquisition": source.acquisition,
            },
        )
        where = str(source.fpath)
    else:
        p = Path(source)
        where = str(p)
        if not p.exists():
            raise RecordingError(f"{p}: no such file or directory")
        root = _bids_root(p)
        if root is None:
            raise RecordingError(
                f"{p}: not inside a BIDS dataset (no dataset_description.json in it or above it)"
            )
        entities = {}
        rel = p.resolve().relative_to(root)
        if p.is_file():
            entities = dict(mne_bids.get_entities_from_fname(p.name, on_error="ignore"))
        else:
            for part in rel.parts:
                if part.startswith("sub-"):
                    entities["subject"] = part[4:]
                elif part.startswith("ses-"):
                    entities["session"] = part[4:]
        entities = {
            k: entities.get(k) for k in ("subject", "session", "task", "run", "acquisition")
        }
    given = {
        "subject": subject,
        "session": session,
        "task": task,
        "run": run,
        "acquisition": acquisition,
    }
    for k, v in given.items():
        if v is not None:
            entities[k] = str(v)

    def one(v: Any) -> Any:
        return None if v is None else [str(v)]

    matches = mne_bids.find_matching_paths(
        root,
        subjects=one(entities["subject"]),
        sessions=one(entities["session"]),
        tasks=one(entities["task"]),
        runs=one(entities["run"]),
        acquisitions=one(entities["acquisition"]),
        suffixes="ieeg",
        extensions=[*BIDS_DATA_EXTENSIONS, ".nwb"],
        datatypes="ieeg",
    )
    matches = sorted({str(m.fpath): m for m in matches}.values(), key=lambda m: str(m.fpath))
    if not matches:
        raise RecordingError(
            f"{where}: no iEEG recording (allowed: a BIDS dataset with "
            f"sub-*/[ses-*/]ieeg/*_ieeg{{{','.join(BIDS_DATA_EXTENSIONS)}}} files; found none"
            f"{_entity_text(entities)} under {root})"
        )
    if len(matches) > 1:
        raise RecordingError(
            f"{where}: {len(matches)} iEEG recordings{_entity_text(entities)} "
            f"({_names([m.basename for m in matches], 4)}); name one: its path, or "
            "subject=, session=, task=, run="
        )
    return matches[0]


def _entity_text(entities: dict[str, Any]) -> str:
    given = [f"{k}={v}" for k, v in entities.items() if v is not None]
    return f" for {', '.join(given)}" if given else ""


# ---- NWB -------------------------------------------------------------------------------------
def read_nwb(
    path: str | Path,
    *,
    lfp_series: str | None = None,
    lfp_channels: Sequence[str] | None = None,
    stim_channel: str | Sequence[str] | None = None,
    require_stim: bool = False,
) -> Recording:
    """Read an NWB file with pynwb.

    ``lfp_series``: the name of the series to read as LFP (default: the one ElectricalSeries
    in ``processing['ecephys']``'s LFP container, else the one in ``acquisition``; any
    TimeSeries can be named). ``lfp_channels``: channels of that series by name (the
    electrodes table's ``label`` column, else ``channel_name``, else the electrode id).
    ``stim_channel``: the names of TimeSeries (current units) and/or TimeIntervals tables
    holding the stimulation (default: the naming convention, see the module docstring).
    ``require_stim``: a file without stimulation is an error.
    """
    (pynwb,) = require("reading NWB", "pynwb")
    p = Path(path)
    where = str(p)
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    if p.is_dir():
        raise RecordingError(f"{p}: a directory, not an NWB file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pynwb.NWBHDF5IO(str(p), "r") as io:
                nwb = io.read()
                return _from_nwb(
                    pynwb, nwb, where, lfp_series, lfp_channels, stim_channel, require_stim
                )
    except RecordingError:
        raise
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise RecordingError(f"{p}: not an NWB file pynwb can read ({first})") from None


def _nwb_series(pynwb, nwb) -> list[tuple[str, Any]]:
    """Every TimeSeries in the file with where it lies: ``acquisition``, ``stimulus``,
    ``processing/<module>`` (containers such as LFP opened)."""
    out: list[tuple[str, Any]] = []

    def add(where: str, obj: Any) -> None:
        if isinstance(obj, pynwb.TimeSeries):
            out.append((where, obj))
        elif hasattr(obj, "electrical_series"):  # LFP, FilteredEphys
            for es in obj.electrical_series.values():
                out.append((f"{where}/{obj.name}", es))
        elif hasattr(obj, "time_series") and isinstance(obj.time_series, dict):
            for ts in obj.time_series.values():
                out.append((f"{where}/{obj.name}", ts))

    for obj in nwb.acquisition.values():
        add("acquisition", obj)
    for obj in nwb.stimulus.values():
        add("stimulus", obj)
    for name, module in nwb.processing.items():
        for obj in module.data_interfaces.values():
            add(f"processing/{name}", obj)
    return out


def _series_values(ts: Any) -> np.ndarray:
    """(n_channels, n_times) in the series' unit (conversion and offset applied)."""
    data = np.asarray(ts.data[:], dtype=float)
    data = data[:, None] if data.ndim == 1 else data.reshape(data.shape[0], -1)
    conversion = float(getattr(ts, "conversion", 1.0) or 1.0)
    offset = float(getattr(ts, "offset", 0.0) or 0.0)
    data = data * conversion + offset
    per_channel = getattr(ts, "channel_conversion", None)
    if per_channel is not None:
        data = data * np.asarray(per_channel[:], dtype=float)[None, :]
    return data.T


def _series_times(ts: Any, n: int) -> np.ndarray:
    if ts.timestamps is not None:
        return np.asarray(ts.timestamps[:], dtype=float)
    return float(ts.starting_time or 0.0) + np.arange(n) / float(ts.rate)


def _from_nwb(pynwb, nwb, where, lfp_series, lfp_channels, stim_channel, require_stim):
    series = _nwb_series(pynwb, nwb)
    by_name: dict[str, tuple[str, Any]] = {}
    for loc, ts in series:
        by_name.setdefault(ts.name, (loc, ts))
    found = _names([f"{loc}/{ts.name} ({type(ts).__name__})" for loc, ts in series])
    electrical = [(loc, ts) for loc, ts in series if isinstance(ts, pynwb.ecephys.ElectricalSeries)]

    if lfp_series is not None:
        if lfp_series not in by_name:
            raise RecordingError(f"{where}: no series {lfp_series!r} (found: {found})")
        loc, es = by_name[lfp_series]
    else:
        preferred = [(loc, ts) for loc, ts in electrical if loc.startswith("processing/ecephys")]
        pool = preferred or [(loc, ts) for loc, ts in electrical if loc == "acquisition"]
        pool = pool or electrical
        if not pool:
            raise RecordingError(
                f"{where}: no LFP (allowed: an ElectricalSeries in processing['ecephys'] or "
                f"acquisition, or lfp_series='NAME'; found: {found})"
            )
        if len(pool) > 1:
            raise RecordingError(
                f"{where}: {len(pool)} ElectricalSeries "
                f"({_names([f'{loc}/{ts.name}' for loc, ts in pool])}); name one: lfp_series='NAME'"
            )
        loc, es = pool[0]

    values = _series_values(es)
    n_ch = values.shape[0]
    is_electrical = isinstance(es, pynwb.ecephys.ElectricalSeries)
    if is_electrical:
        table = es.electrodes.table
        rows = list(es.electrodes.data[:])
        columns = set(table.colnames)
        label_col = next((c for c in ("label", "channel_name", "name") if c in columns), None)
        type_col = next((c for c in ("type", "channel_type") if c in columns), None)
        ids = list(table.id[:])
        names = [str(table[label_col][r]) if label_col else str(ids[r]) for r in rows]
        types = [str(table[type_col][r]).lower() if type_col else "ecephys" for r in rows]
        units = ["V"] * n_ch
    else:
        names = [es.name] if n_ch == 1 else [f"{es.name}[{i}]" for i in range(n_ch)]
        types = ["misc"] * n_ch
        unit = str(es.unit)
        units = ["V" if unit.lower() in ("v", "volt", "volts") else unit] * n_ch
    if len(names) != n_ch:
        raise RecordingError(
            f"{where}: {loc}/{es.name} has {n_ch} channels but {len(names)} electrodes"
        )

    pick = list(range(n_ch))
    wanted = _as_list(lfp_channels)
    if wanted is not None:
        _require_channels(wanted, names, where, _names(names), f" in {loc}/{es.name}")
        pick = [names.index(c) for c in wanted]

    times = _series_times(es, values.shape[1])
    if es.timestamps is None:
        sfreq, start = float(es.rate), float(es.starting_time or 0.0)
    else:
        if len(times) < 2:
            raise RecordingError(f"{where}: {loc}/{es.name} has fewer than 2 samples")
        d = np.diff(times)
        step = float(np.median(d))
        if not (step > 0 and np.allclose(d, step, rtol=1e-3)):
            raise RecordingError(
                f"{where}: {loc}/{es.name} has irregular timestamps (allowed: a regularly "
                "sampled series)"
            )
        sfreq, start = 1.0 / step, float(times[0])

    # Stimulation: TimeSeries in a current unit and/or TimeIntervals tables.
    intervals = dict(nwb.intervals.items()) if nwb.intervals is not None else {}
    stim = _as_list(stim_channel)
    if stim is not None:
        missing = [s for s in stim if s not in by_name and s not in intervals]
        if missing:
            tables = _names(list(intervals))
            raise RecordingError(
                f"{where}: no series or intervals table {missing[0]!r} (found series: "
                f"{found}; intervals: {tables})"
            )
        stim_series = [by_name[s] for s in stim if s in by_name]
        stim_tables = [intervals[s] for s in stim if s in intervals and s not in by_name]
    else:
        stim_series = [(lc, ts) for lc, ts in series if STIM_NAME.match(ts.name) and ts is not es]
        stim_tables = [intervals[STIM_INTERVALS]] if STIM_INTERVALS in intervals else []

    stim_ma = stim_times = None
    stim_names: list[str] = []
    if stim_series:
        rows, base = [], None
        for lc, ts in stim_series:
            factor = _to_ma(str(ts.unit), where, f"{lc}/{ts.name}")
            v = _series_values(ts) * factor
            t = _series_times(ts, v.shape[1])
            if base is None:
                base = t
            elif len(t) != len(base) or not np.allclose(t, base):
                raise RecordingError(
                    f"{where}: stimulation series {stim_series[0][1].name!r} and {ts.name!r} "
                    "have different sample times (allowed: one time base; name one with "
                    "stim_channel=)"
                )
            rows.append(v)
            k = v.shape[0]
            stim_names += [ts.name] if k == 1 else [f"{ts.name}[{i}]" for i in range(k)]
        stim_ma, stim_times = np.vstack(rows), base

    events: list[StimEvent] = []
    for table in stim_tables:
        cols = set(table.colnames)
        start_t = np.asarray(table["start_time"][:], dtype=float)
        stop_t = np.asarray(table["stop_time"][:], dtype=float)
        amp = (
            np.asarray(table[AMPLITUDE_COLUMN][:], dtype=float)
            if AMPLITUDE_COLUMN in cols
            else np.full(start_t.shape, np.nan)
        )
        for a, b, m in zip(start_t, stop_t, amp, strict=True):
            events.append(StimEvent(float(a), float(b - a), float(m), table.name))
    if require_stim and stim_ma is None and not events:
        raise RecordingError(
            f"{where}: no stimulation (required: a TimeSeries named stimulation_amplitude in "
            f"a current unit, or a TimeIntervals table '{STIM_INTERVALS}'; found series: "
            f"{found}; intervals: {_names(list(intervals))})"
        )
    return Recording(
        source=where,
        format="nwb",
        lfp=np.ascontiguousarray(values[pick]),
        sfreq=float(sfreq),
        ch_names=tuple(names[i] for i in pick),
        ch_types=tuple(types[i] for i in pick),
        lfp_units=tuple(units[i] for i in pick),
        start_s=start,
        stim_ma=stim_ma,
        stim_names=tuple(stim_names),
        stim_times_s=stim_times,
        stim_events=tuple(events),
        info={
            "lfp_series": f"{loc}/{es.name}",
            "session_description": nwb.session_description,
            "identifier": nwb.identifier,
        },
    )
