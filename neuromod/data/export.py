"""Export a run's logged evaluation episodes as iEEG-BIDS (mne-bids) or NWB (pynwb).

What is exported is what ``episodes.mcap`` logs (docs/telemetry.md): the sensed LFP (the
device's input, every sample, where the run logged it: ``outputs.log_lfp``, the default),
and per control period the measured, estimated and true biomarker, the proposed and applied
amplitude per stimulation channel, and the shield's interventions. With an LFP a recording
runs at the LFP's rate and the per-period channels are held over their period; without one
(a log written with ``log_lfp = false`` or before ``/lfp``) it runs at the control rate.
docs/data.md has the layout of both formats.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import re
import shutil
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neuromod.data._extra import require
from neuromod.data.episodes import Episode, EpisodesError, load_episodes

FORMATS = ("bids", "nwb")
NWB_NAME = "episodes.nwb"

BIOMARKER_UNIT = "n/a"
"""BIDS units of the biomarker channels: a ratio to the patient's untreated level."""
NWB_BIOMARKER_UNIT = "a.u."
VOLTS_PER = {"V": 1.0, "mV": 1e-3, "uV": 1e-6, "µV": 1e-6}
"""The logged LFP units that are voltages, and their size in volts; any other unit (``a.u.``,
a model's own units) is exported as it is, never as a voltage."""
LFP = "lfp"
LFP_DESCRIPTION = (
    "the sensed LFP, the device's input: the simulated recording after the front end's noise, "
    "stimulation artifact, saturation and dropouts (NaN), {unit}"
)
HELD = " (one value per control period, held over its {ms:g} ms)"

BIOMARKERS = (
    (
        "biomarker_measured",
        "measured",
        "the biomarker the device sensed this control period (its feature of the sensed LFP, "
        "e.g. beta band power), normalized to the patient's untreated level; NaN: dropout",
    ),
    (
        "biomarker_estimate",
        "estimate",
        "the device's estimate of the biomarker (its filter's output), same units",
    ),
    (
        "biomarker_true",
        "biomarker_true",
        "ground truth biomarker of the simulated patient, same units (never seen by the "
        "device; for scoring)",
    ),
)
APPLIED = "stimulation_amplitude_ch{}"
PROPOSED = "stimulation_proposed_ch{}"
APPLIED_DESCRIPTION = "stimulation amplitude applied on channel {} (the shield's output u*), mA"
PROPOSED_DESCRIPTION = "the controller's proposed amplitude on channel {} (before the shield), mA"
INTERVENTION = "intervention"
DETECTION = "detection"
EVENT_COLUMNS = {
    "trial_type": "'intervention': the safety shield changed the controller's command in this "
    "control period; 'detection': the device's seizure detector reported a detection from "
    "this onset for this duration",
    "fallback": "why the shield fell back to a safe command (n/a: it did not)",
    "reasons": "every reason the command departed from the proposal, ';'-separated "
    "(safety.wrappers.INPUT_REASONS; n/a: none logged)",
    "distance_ma": "|u* - u|, the distance between applied and proposed amplitudes, mA",
}


EPISODE_COLUMNS = (
    ("controller", "controller name"),
    ("patient", "held-out patient id"),
    ("episode", "evaluation episode index"),
)
"""The NWB tables' first columns: which episode a row belongs to."""


class ExportError(ValueError):
    """An export that cannot be written (one line: what and why)."""


@dataclass
class ExportResult:
    format: str
    out: Path
    """The BIDS root, or the NWB file."""
    episodes: list[tuple[str, int, int]] = field(default_factory=list)
    """(controller, patient, episode) of every exported episode, in order."""
    files: list[Path] = field(default_factory=list)
    """The data files written (BIDS: one .vhdr per episode; NWB: the one file)."""


def default_out(run_dir: str | Path, fmt: str) -> Path:
    """Where ``export`` writes without ``--out``: RUN_DIR/export/<format>."""
    return Path(run_dir) / "export" / fmt


def export_run(
    run_dir: str | Path, fmt: str, out: str | Path | None = None, *, overwrite: bool = False
) -> ExportResult:
    """Export the run in ``run_dir`` as ``fmt`` (``bids`` or ``nwb``) to directory ``out``
    (default :func:`default_out`). Raises ExportError / EpisodesError (one line), or
    MissingExtraError where the ``[data]`` extra is not installed."""
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r} is not allowed (allowed: {', '.join(FORMATS)})")
    out = default_out(run_dir, fmt) if out is None else Path(out)
    if fmt == "bids":
        return export_bids(run_dir, out, overwrite=overwrite)
    return export_nwb(run_dir, out, overwrite=overwrite)


# ---- BIDS ------------------------------------------------------------------------------------
def bids_label(text: str) -> str:
    """``text`` as a BIDS label: letters and digits only (``dual_threshold`` ->
    ``dualthreshold``)."""
    return re.sub(r"[^A-Za-z0-9]", "", text)


def _prepare_bids_root(root: Path, overwrite: bool) -> None:
    """Make ``root`` an empty directory; clear it only with ``overwrite`` and only where it
    holds an earlier neuromod export (its dataset_description.json says so)."""
    if root.exists() and not root.is_dir():
        raise ExportError(f"{root}: exists and is not a directory")
    if root.is_dir() and any(root.iterdir()):
        if not overwrite:
            raise ExportError(f"{root}: exists and is not empty (pass --overwrite to replace it)")
        try:
            desc = json.loads((root / "dataset_description.json").read_text(encoding="utf-8"))
            ours = any(g.get("Name") == "neuromod" for g in desc.get("GeneratedBy", []))
        except (OSError, ValueError, AttributeError, TypeError):
            ours = False
        if not ours:
            raise ExportError(
                f"{root}: not a neuromod BIDS export; --overwrite replaces only an earlier "
                "export (choose another --out)"
            )
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)


def export_bids(run_dir: str | Path, root: str | Path, *, overwrite: bool = False) -> ExportResult:
    """One iEEG-BIDS dataset at ``root``: one recording per logged episode, ``sub-<patient>``
    ``task-<controller>`` ``run-<episode>``, BrainVision (float32).

    With the logged LFP: the sensed LFP as DBS channels (volts where the model's unit is a
    voltage, else ``n/a``) at its rate, the per-period channels held over their period (MISC).
    mne-bids writes everything, then ``channels.tsv`` (types, units, descriptions) and the
    ``ieeg.json`` channel counts are set to what the channels are. Without an LFP (not
    logged) a recording runs at the control rate; mne-bids' writer accepts an ``ieeg``
    recording only with a SEEG, ECOG or DBS channel, so the first biomarker channel is handed
    to it typed DBS and then set to MISC (docs/data.md).
    """
    mne, mne_bids, _pybv, pd = require("--format bids", "mne", "mne_bids", "pybv", "pandas")
    from neuromod import __version__

    run_dir, root = Path(run_dir), Path(root)
    episodes = load_episodes(run_dir)
    tasks: dict[str, str] = {}
    for ep in episodes:
        label = bids_label(ep.controller)
        if not label:
            raise ExportError(
                f"controller {ep.controller!r} has no letter or digit for a BIDS task"
            )
        if tasks.setdefault(label, ep.controller) != ep.controller:
            raise ExportError(
                f"controllers {tasks[label]!r} and {ep.controller!r} are both BIDS task {label!r}"
            )
    width = max(2, len(str(max(ep.patient for ep in episodes))))
    _prepare_bids_root(root, overwrite)
    result = ExportResult("bids", root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pybv: non-voltage units; mne-bids: conversion notes
        for ep in episodes:
            bp = mne_bids.BIDSPath(
                subject=f"{ep.patient:0{width}d}",
                task=bids_label(ep.controller),
                run=ep.episode,
                datatype="ieeg",
                root=root,
            )
            _write_bids_episode(mne, mne_bids, pd, ep, bp)
            result.episodes.append(ep.key)
            result.files.append(bp.fpath)
        mne_bids.make_dataset_description(
            path=root,
            name=f"neuromod export of run {run_dir.resolve().name}",
            dataset_type="raw",
            generated_by=[
                {
                    "Name": "neuromod",
                    "Version": __version__,
                    "Description": "neuromod export: logged evaluation episodes of a simulated "
                    "closed-loop neuromodulation run"
                    + (
                        " (the sensed LFP and the per-period device signals)"
                        if all(ep.lfp is not None for ep in episodes)
                        else " (per control period; no LFP logged for some or all episodes)"
                    ),
                }
            ],
            overwrite=True,
            verbose="error",
        )
    (root / "README").write_text(_bids_readme(run_dir, episodes), encoding="utf-8")
    return result


def _channels(ep: Episode) -> list[tuple[str, np.ndarray, str, str]]:
    """(name, values, BIDS units, description) of the episode's per-period channels."""
    out = [(name, getattr(ep, attr), BIOMARKER_UNIT, desc) for name, attr, desc in BIOMARKERS]
    for i in range(ep.n_channels):
        out.append((APPLIED.format(i), ep.applied_ma[:, i], "mA", APPLIED_DESCRIPTION.format(i)))
    for i in range(ep.n_channels):
        out.append((PROPOSED.format(i), ep.proposed_ma[:, i], "mA", PROPOSED_DESCRIPTION.format(i)))
    return out


def lfp_names(n: int) -> list[str]:
    """The exported LFP channels' names: ``lfp``, or ``lfp_ch0``, ``lfp_ch1``, ..."""
    return [LFP] if n == 1 else [f"{LFP}_ch{i}" for i in range(n)]


def _lfp_description(unit: str) -> str:
    if unit in VOLTS_PER:
        return LFP_DESCRIPTION.format(unit="a voltage")
    return LFP_DESCRIPTION.format(unit=f"in the patient model's own units ({unit}), not volts")


def _write_bids_episode(mne, mne_bids, pd, ep: Episode, bp) -> None:
    FIFF = mne.io.constants.FIFF
    channels = _channels(ep)
    if ep.lfp is None:
        sfreq = round(1.0 / ep.dt_s, 6)
        hold, n_lfp, volts = 1, 0, None
        # Typed DBS for mne-bids' ieeg check only (see export_bids), then MISC.
        types = ["dbs"] + ["misc"] * (len(channels) - 1)
    else:
        sfreq = float(ep.lfp_rate_hz)
        hold, n_lfp = round(ep.dt_s * sfreq), ep.lfp.shape[0]
        volts = VOLTS_PER.get(str(ep.lfp_unit))
        held = HELD.format(ms=ep.dt_s * 1000)
        channels = [(n, v, u, d + held) for n, v, u, d in channels]
        desc = _lfp_description(str(ep.lfp_unit))
        units = "n/a" if volts is None else "V"
        lfp = [(name, ep.lfp[i], units, desc) for i, name in enumerate(lfp_names(n_lfp))]
        channels = lfp + channels
        types = ["dbs"] * n_lfp + ["misc"] * (len(channels) - n_lfp)
    info = mne.create_info([c[0] for c in channels], sfreq, types)
    # Unitless to MNE, so BrainVision stores the values as they are (pybv scales only
    # voltages), except an LFP in volts, which MNE holds in V and BrainVision in uV.
    for i, ch in enumerate(info["chs"]):
        ch["unit"] = FIFF.FIFF_UNIT_V if i < n_lfp and volts is not None else FIFF.FIFF_UNIT_NONE
    rows = [np.repeat(np.asarray(c[1], float), hold) for c in channels[n_lfp:]]
    if n_lfp:
        rows = [np.asarray(ep.lfp, float) * (1.0 if volts is None else volts), *rows]
    raw = mne.io.RawArray(np.vstack(rows), info, verbose="error")
    rows = _events(ep)
    metadata = None
    if rows:
        raw.set_annotations(
            mne.Annotations(
                onset=[r[0] * hold / sfreq for r in rows],
                duration=[r[1] * hold / sfreq for r in rows],
                description=[r[2] for r in rows],
            )
        )
        metadata = pd.DataFrame(
            {
                "trial_type": [r[2] for r in rows],
                "fallback": [r[3] for r in rows],
                "reasons": [r[4] for r in rows],
                "distance_ma": [r[5] for r in rows],
            }
        )
    mne_bids.write_raw_bids(
        raw,
        bp,
        format="BrainVision",
        allow_preload=True,
        overwrite=True,
        event_metadata=metadata,
        extra_columns_descriptions=dict(EVENT_COLUMNS) if metadata is not None else None,
        verbose="error",
    )
    _fix_channels_tsv(bp, channels, n_lfp)
    sidecar = bp.copy().update(suffix="ieeg", extension=".json")
    if n_lfp:
        clock = (
            f"the sensed LFP at {sfreq:g} Hz; the per-period channels hold each control "
            f"period's value ({ep.dt_s * 1000:g} ms, {hold} samples): samples "
            f"{hold}k to {hold}k + {hold - 1} are the episode's k-th logged step"
        )
    else:
        clock = (
            f"no LFP logged; one sample per control period ({ep.dt_s * 1000:g} ms): sample "
            "k is the episode's k-th logged step"
        )
    mne_bids.update_sidecar_json(
        sidecar,
        {
            "TaskDescription": (
                f"neuromod controller {ep.controller!r}, held-out patient {ep.patient}, "
                f"evaluation episode {ep.episode}: {clock}"
            ),
            "Manufacturer": "n/a (neuromod: a simulated recording)",
            "ECOGChannelCount": 0,
            "SEEGChannelCount": 0,
            "MiscChannelCount": len(channels) - n_lfp,
        },
        verbose="error",
    )


def _events(ep: Episode) -> list[tuple[int, int, str, str, str, float | str]]:
    """The episode's events, (first step, steps, trial_type, fallback, reasons, distance_ma),
    in MNE's annotation order (onset, then duration, then as listed): one ``intervention``
    per period the shield changed the command, one ``detection`` per run of the device's
    seizure-detector flag (where the run had a detector)."""
    rows: list[tuple[int, int, str, str, str, float | str]] = [
        (
            int(k),
            1,
            INTERVENTION,
            ep.fallback[k] or "n/a",
            ";".join(ep.reasons[k]) or "n/a",
            float(ep.distance_ma[k]),
        )
        for k in np.flatnonzero(ep.intervened)
    ]
    rows += [(a, d, DETECTION, "n/a", "n/a", "n/a") for a, d in ep.detection_runs()]
    order = sorted(range(len(rows)), key=lambda i: (rows[i][0], rows[i][1], i))
    return [rows[i] for i in order]


def _fix_channels_tsv(bp, channels: list[tuple[str, np.ndarray, str, str]], n_lfp: int) -> None:
    """channels.tsv as the channels are: the LFP DBS (its units as mne-bids wrote them for a
    voltage, else n/a), the rest MISC, with their units, and what each channel holds."""
    path = bp.copy().update(suffix="channels", extension=".tsv").fpath
    with open(path, encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        fields, rows = list(reader.fieldnames or []), list(reader)
    meta = {name: (i < n_lfp, units, desc) for i, (name, _, units, desc) in enumerate(channels)}
    for row in rows:
        is_lfp, units, desc = meta[row["name"]]
        if is_lfp:
            row.update(type="DBS", description=desc)
            if units == "n/a":
                row["units"] = units
        else:
            row.update(type="MISC", units=units, description=desc)
    with open(path, "w", encoding="utf-8", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, delimiter="\t", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _bids_readme(run_dir: Path, episodes: list[Episode]) -> str:
    controllers = sorted({ep.controller for ep in episodes})
    with_lfp = sum(ep.lfp is not None for ep in episodes)
    if with_lfp == len(episodes):
        signal = (
            "Each recording holds the sensed LFP (channel lfp, or lfp_ch<i>, typed DBS), the "
            "device's input: the simulated patient's signal after the sensor's noise, "
            "stimulation artifact, saturation and dropouts (NaN), at its own rate. Its units "
            "are volts only where the patient model's are (a recorded LFP, replayed); the "
            "built-in models' LFP is in model units and its channels.tsv units are n/a. The "
            "per-period channels below hold each control period's value over that period."
        )
    else:
        signal = (
            f"{len(episodes) - with_lfp} of {len(episodes)} recordings have no LFP (the run "
            "logged none: outputs.log_lfp = false, or a log older than the /lfp topic): "
            "those have one sample per control period, at the control rate. "
            + (
                "The others hold the sensed LFP (channel lfp, typed DBS) at its own rate, the "
                "per-period channels held over their period."
                if with_lfp
                else ""
            )
        )
    return (
        f"neuromod export of run {run_dir.resolve().name}\n"
        "=============================================\n\n"
        "Simulated closed-loop neuromodulation: the logged evaluation episodes of a neuromod "
        "run (episodes.mcap), one iEEG recording per episode: sub-<patient> (a held-out "
        "virtual patient), task-<controller> (letters and digits of the controller's name), "
        "run-<episode>.\n\n"
        f"{signal}\n\n"
        "biomarker_measured is the per-period biomarker the device sensed (normalized to the "
        "patient's untreated level, NaN for a dropout), biomarker_estimate the device's "
        "estimate, biomarker_true the simulator's ground truth. "
        "stimulation_amplitude_ch<i> is the amplitude applied on stimulation channel i "
        "(after the safety shield), stimulation_proposed_ch<i> the controller's proposal, "
        "both in mA. These channels are MISC. events.tsv has one 'intervention' event per "
        "control period in which the shield changed the command, with its fallback, reasons "
        "and distance_ma.\n\n"
        f"Controllers: {', '.join(controllers)}.\n\n"
        "Written by neuromod (`neuromod export RUN_DIR --format bids`) with MNE-BIDS.\n\n"
        "References\n----------\n"
        "Holdgraf, C., et al. (2019). iEEG-BIDS, extending the Brain Imaging Data Structure "
        "specification to human intracranial electrophysiology. Scientific Data, 6, 102. "
        "https://doi.org/10.1038/s41597-019-0105-7\n\n"
        "Appelhoff, S., et al. (2019). MNE-BIDS: Organizing electrophysiological data into "
        "the BIDS format and facilitating their analysis. Journal of Open Source Software, "
        "4(44), 1896. https://doi.org/10.21105/joss.01896\n"
    )


# ---- NWB -------------------------------------------------------------------------------------
def _session_start(run_dir: Path) -> _dt.datetime:
    """When the run started (summary.json timing.started), else the log's modification time."""
    try:
        started = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))["timing"][
            "started"
        ]
        t = _dt.datetime.fromisoformat(str(started))
    except (OSError, ValueError, KeyError, TypeError):
        t = _dt.datetime.fromtimestamp((run_dir / "episodes.mcap").stat().st_mtime)
    return t if t.tzinfo is not None else t.astimezone()


def _nwb_lfp(episodes: list[Episode]) -> tuple[np.ndarray, float, str] | None:
    """The run's LFP on the NWB timeline, (samples, channels), its rate and unit; NaN for an
    episode that logged none. None where no episode did. Raises ExportError where episodes
    disagree on the LFP's rate, unit or channels (one file, one series)."""
    with_lfp = [ep for ep in episodes if ep.lfp is not None]
    if not with_lfp:
        return None
    kinds = {(ep.lfp_rate_hz, ep.lfp_unit, ep.lfp.shape[0]) for ep in with_lfp}
    if len(kinds) > 1:
        raise ExportError(
            f"episodes log LFPs of different rates, units or channel counts {sorted(kinds)} "
            "(one NWB file holds one LFP series)"
        )
    ((rate, unit, width),) = kinds
    spp = round(episodes[0].dt_s * rate)
    parts = [
        ep.lfp.T if ep.lfp is not None else np.full((ep.n_steps * spp, width), np.nan)
        for ep in episodes
    ]
    return np.concatenate(parts, axis=0), float(rate), str(unit)


def export_nwb(
    run_dir: str | Path, out_dir: str | Path, *, overwrite: bool = False
) -> ExportResult:
    """One NWB file, ``out_dir/episodes.nwb``, for the whole run: the episodes laid end to
    end on one timeline (control-rate sample j at j / rate s), an ``episodes``
    TimeIntervals table saying which span is which, the biomarkers and amplitudes as
    TimeSeries at the control rate, the sensed LFP where logged (an ``ElectricalSeries`` on
    a simulated DBS lead where its unit is a voltage, else a TimeSeries in its own unit) at
    its rate on the same timeline, and an ``interventions`` TimeIntervals table
    (docs/data.md)."""
    (pynwb,) = require("--format nwb", "pynwb")
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries
    from pynwb.ecephys import ElectricalSeries
    from pynwb.epoch import TimeIntervals

    from neuromod import __version__

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    episodes = load_episodes(run_dir)
    dts = sorted({round(ep.dt_s, 9) for ep in episodes})
    if len(dts) > 1:
        raise ExportError(f"episodes have different control periods {dts} s (one file, one rate)")
    rate = round(1.0 / episodes[0].dt_s, 6)
    widths = {ep.n_channels for ep in episodes}
    if len(widths) > 1:
        raise ExportError(f"episodes have different numbers of stimulation channels {widths}")
    path = out_dir / NWB_NAME
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir}: exists and is not a directory")
    if path.exists():
        if not overwrite:
            raise ExportError(f"{path}: exists (pass --overwrite to replace it)")
        if path.is_dir():
            raise ExportError(f"{path}: a directory, not an NWB file")
        path.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)

    nwb = NWBFile(
        session_description=(
            f"neuromod run {run_dir.resolve().name}: the logged evaluation episodes laid end "
            "to end (see the episodes table); the device's signals one sample per control "
            "period, the sensed LFP (where logged) at its own rate"
        ),
        identifier=str(uuid.uuid4()),
        session_start_time=_session_start(run_dir),
        experiment_description="Simulated closed-loop neuromodulation (neuromod)",
        notes=f"written by neuromod {__version__} (neuromod export RUN_DIR --format nwb)",
    )

    def cat(attr: str) -> np.ndarray:
        return np.concatenate([getattr(ep, attr) for ep in episodes], axis=0)

    def series(name: str, data: np.ndarray, unit: str, description: str) -> TimeSeries:
        return TimeSeries(
            name=name,
            data=data,
            unit=unit,
            rate=rate,
            starting_time=0.0,
            description=description,
        )

    (m_name, m_attr, m_desc), (e_name, e_attr, e_desc), (t_name, t_attr, t_desc) = BIOMARKERS
    nwb.add_acquisition(series(m_name, cat(m_attr), NWB_BIOMARKER_UNIT, m_desc))
    nwb.add_stimulus(
        series(
            "stimulation_amplitude",
            cat("applied_ma"),
            "mA",
            "stimulation amplitude applied per channel (columns), the shield's output u*",
        )
    )
    control = nwb.create_processing_module("control", "the device's estimate and commands")
    control.add(series(e_name, cat(e_attr), NWB_BIOMARKER_UNIT, e_desc))
    control.add(
        series(
            "stimulation_proposed",
            cat("proposed_ma"),
            "mA",
            "the controller's proposed amplitude per channel (columns), before the shield",
        )
    )
    truth = nwb.create_processing_module(
        "ground_truth", "the simulator's, never seen by the device"
    )
    truth.add(series(t_name, cat(t_attr), NWB_BIOMARKER_UNIT, t_desc))
    lfp = _nwb_lfp(episodes)
    if lfp is not None:
        data, lfp_rate, unit = lfp
        volts = VOLTS_PER.get(unit)
        desc = _lfp_description(unit) + (
            "; NaN also where an episode logged no LFP"
            if any(e.lfp is None for e in episodes)
            else ""
        )
        if volts is None:
            nwb.add_acquisition(
                TimeSeries(
                    name=LFP,
                    data=data,
                    unit=unit,
                    rate=lfp_rate,
                    starting_time=0.0,
                    description=desc + " (a TimeSeries: not a voltage, so no ElectricalSeries)",
                )
            )
        else:
            device = nwb.create_device(
                name="simulated_lead", description="the simulated patient's sensing contacts"
            )
            group = nwb.create_electrode_group(
                name="simulated_lead",
                description="a neuromod virtual patient's sensing contact(s)",
                location="simulated (virtual patient)",
                device=device,
            )
            for _ in range(data.shape[1]):
                nwb.add_electrode(group=group, location="simulated (virtual patient)")
            region = nwb.create_electrode_table_region(
                list(range(data.shape[1])), "the simulated sensing contact(s)"
            )
            nwb.add_acquisition(
                ElectricalSeries(
                    name=LFP,
                    data=data,
                    electrodes=region,
                    rate=lfp_rate,
                    starting_time=0.0,
                    conversion=volts,
                    description=desc,
                )
            )

    def intervals(name: str, description: str, *columns: tuple[str, str]) -> TimeIntervals:
        """A TimeIntervals table whose first columns say which episode a row belongs to."""
        t = TimeIntervals(name=name, description=description)
        for col, desc in (*EPISODE_COLUMNS, *columns):
            t.add_column(name=col, description=desc)
        return t

    table = intervals(
        "episodes",
        "which span of the timeline is which episode",
        ("first_t_s", "the first step's t_s in the run's log, s"),
        ("n_steps", "logged control periods"),
    )
    inter = intervals(
        "interventions",
        "control periods in which the safety shield changed the controller's command",
        ("step", "the step's index in its episode"),
        ("fallback", "why the shield fell back ('' where it did not)"),
        ("reasons", "every reason the command departed from the proposal, ';'-separated"),
        ("distance_ma", "|u* - u|, mA"),
    )
    det = intervals(
        "detections",
        "runs of control periods in which the device's seizure detector reported a detection "
        "(runs with a detector only)",
        ("step", "the run's first step in its episode"),
        ("n_steps", "the run's control periods"),
    )
    j = 0
    for ep in episodes:
        for a, d in ep.detection_runs():
            det.add_interval(
                start_time=(j + a) / rate,
                stop_time=(j + a + d) / rate,
                controller=ep.controller,
                patient=ep.patient,
                episode=ep.episode,
                step=a,
                n_steps=d,
            )
        table.add_interval(
            start_time=j / rate,
            stop_time=(j + ep.n_steps) / rate,
            controller=ep.controller,
            patient=ep.patient,
            episode=ep.episode,
            first_t_s=float(ep.t_s[0]),
            n_steps=ep.n_steps,
        )
        for k in np.flatnonzero(ep.intervened):
            inter.add_interval(
                start_time=(j + k) / rate,
                stop_time=(j + k + 1) / rate,
                controller=ep.controller,
                patient=ep.patient,
                episode=ep.episode,
                step=int(k),
                fallback=ep.fallback[k] or "",
                reasons=";".join(ep.reasons[k]),
                distance_ma=float(ep.distance_ma[k]),
            )
        j += ep.n_steps
    nwb.add_time_intervals(table)
    for intervals in (inter, det):
        if len(intervals) > 0:  # pynwb cannot write an empty typed table
            nwb.add_time_intervals(intervals)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with NWBHDF5IO(str(path), "w") as io:
            io.write(nwb)
    result = ExportResult("nwb", path, [ep.key for ep in episodes], [path])
    return result


__all__ = [
    "FORMATS",
    "EpisodesError",
    "ExportError",
    "ExportResult",
    "bids_label",
    "default_out",
    "export_bids",
    "export_nwb",
    "export_run",
]
