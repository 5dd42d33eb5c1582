"""Export a run's logged evaluation episodes as iEEG-BIDS (mne-bids) or NWB (pynwb).

What is exported is what ``episodes.mcap`` logs per control period (docs/telemetry.md): the
measured, estimated and true biomarker, the proposed and applied amplitude per stimulation
channel, and the shield's interventions. The raw LFP is not logged, so no export holds it:
the sensed signal exported is the per-period biomarker, at the control rate. docs/data.md
has the layout of both formats.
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

BIOMARKERS = (
    (
        "biomarker_measured",
        "measured",
        "the biomarker the device sensed this control period (beta band power of the sensed "
        "LFP), normalized to the patient's untreated level; NaN: dropout. Not the raw LFP",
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
EVENT_COLUMNS = {
    "trial_type": "'intervention': the safety shield changed the controller's command in this "
    "control period",
    "fallback": "why the shield fell back to a safe command (n/a: it did not)",
    "reasons": "every reason the command departed from the proposal, ';'-separated "
    "(safety.wrappers.INPUT_REASONS; n/a: none logged)",
    "distance_ma": "|u* - u|, the distance between applied and proposed amplitudes, mA",
}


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
    ``task-<controller>`` ``run-<episode>``, BrainVision (float32), at the control rate.

    mne-bids writes everything; its writer accepts an ``ieeg`` recording only with a SEEG,
    ECOG or DBS channel, and a run's log has no LFP, so the first biomarker channel is handed
    to it typed DBS and ``channels.tsv`` (types, units, descriptions) and the ``ieeg.json``
    channel counts are then set to what the channels are (docs/data.md).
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
                    "closed-loop neuromodulation run (per control period; no raw LFP)",
                }
            ],
            overwrite=True,
            verbose="error",
        )
    (root / "README").write_text(_bids_readme(run_dir, episodes), encoding="utf-8")
    return result


def _channels(ep: Episode) -> list[tuple[str, np.ndarray, str, str]]:
    """(name, values, BIDS units, description) of the episode's channels, in order."""
    out = [(name, getattr(ep, attr), BIOMARKER_UNIT, desc) for name, attr, desc in BIOMARKERS]
    for i in range(ep.n_channels):
        out.append((APPLIED.format(i), ep.applied_ma[:, i], "mA", APPLIED_DESCRIPTION.format(i)))
    for i in range(ep.n_channels):
        out.append((PROPOSED.format(i), ep.proposed_ma[:, i], "mA", PROPOSED_DESCRIPTION.format(i)))
    return out


def _write_bids_episode(mne, mne_bids, pd, ep: Episode, bp) -> None:
    channels = _channels(ep)
    sfreq = round(1.0 / ep.dt_s, 6)
    # Typed DBS for mne-bids' ieeg check only (see export_bids); every channel unitless to
    # MNE so BrainVision stores the values as they are (pybv scales only voltages).
    types = ["dbs"] + ["misc"] * (len(channels) - 1)
    info = mne.create_info([c[0] for c in channels], sfreq, types)
    for ch in info["chs"]:
        ch["unit"] = mne.io.constants.FIFF.FIFF_UNIT_NONE
    raw = mne.io.RawArray(np.vstack([c[1] for c in channels]), info, verbose="error")
    steps = np.flatnonzero(ep.intervened)
    metadata = None
    if steps.size:
        raw.set_annotations(
            mne.Annotations(
                onset=steps / sfreq,
                duration=np.full(steps.size, 1.0 / sfreq),
                description=[INTERVENTION] * steps.size,
            )
        )
        metadata = pd.DataFrame(
            {
                "trial_type": [INTERVENTION] * steps.size,
                "fallback": [ep.fallback[k] or "n/a" for k in steps],
                "reasons": [";".join(ep.reasons[k]) or "n/a" for k in steps],
                "distance_ma": [float(ep.distance_ma[k]) for k in steps],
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
    _fix_channels_tsv(bp, channels)
    sidecar = bp.copy().update(suffix="ieeg", extension=".json")
    n = len(channels)
    mne_bids.update_sidecar_json(
        sidecar,
        {
            "TaskDescription": (
                f"neuromod controller {ep.controller!r}, held-out patient {ep.patient}, "
                f"evaluation episode {ep.episode}: one sample per control period "
                f"({ep.dt_s * 1000:g} ms); sample k is the episode's k-th logged step"
            ),
            "ECOGChannelCount": 0,
            "SEEGChannelCount": 0,
            "MiscChannelCount": n,
        },
        verbose="error",
    )


def _fix_channels_tsv(bp, channels: list[tuple[str, np.ndarray, str, str]]) -> None:
    """channels.tsv as the channels are: MISC, the units and what each channel holds."""
    path = bp.copy().update(suffix="channels", extension=".tsv").fpath
    with open(path, encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        fields, rows = list(reader.fieldnames or []), list(reader)
    meta = {name: (units, desc) for name, _, units, desc in channels}
    for row in rows:
        units, desc = meta[row["name"]]
        row.update(type="MISC", units=units, description=desc)
    with open(path, "w", encoding="utf-8", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, delimiter="\t", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _bids_readme(run_dir: Path, episodes: list[Episode]) -> str:
    controllers = sorted({ep.controller for ep in episodes})
    return (
        f"neuromod export of run {run_dir.resolve().name}\n"
        "=============================================\n\n"
        "Simulated closed-loop neuromodulation: the logged evaluation episodes of a neuromod "
        "run (episodes.mcap), one iEEG recording per episode: sub-<patient> (a held-out "
        "virtual patient), task-<controller> (letters and digits of the controller's name), "
        "run-<episode>.\n\n"
        "Each recording has one sample per control period, at the control rate. The raw LFP "
        "is not logged by neuromod and is not here: biomarker_measured is the per-period "
        "biomarker the device sensed (normalized to the patient's untreated level, NaN for a "
        "dropout), biomarker_estimate the device's estimate, biomarker_true the simulator's "
        "ground truth. stimulation_amplitude_ch<i> is the amplitude applied on stimulation "
        "channel i (after the safety shield), stimulation_proposed_ch<i> the controller's "
        "proposal, both in mA. Every channel is MISC. events.tsv has one 'intervention' "
        "event per control period in which the shield changed the command, with its "
        "fallback, reasons and distance_ma.\n\n"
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


def export_nwb(
    run_dir: str | Path, out_dir: str | Path, *, overwrite: bool = False
) -> ExportResult:
    """One NWB file, ``out_dir/episodes.nwb``, for the whole run: the episodes laid end to
    end on one timeline at the control rate (sample j at j / rate s), an ``episodes``
    TimeIntervals table saying which span is which, the biomarkers and amplitudes as
    TimeSeries (no ElectricalSeries: nothing logged is a voltage on electrodes), and an
    ``interventions`` TimeIntervals table (docs/data.md)."""
    (pynwb,) = require("--format nwb", "pynwb")
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries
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
            f"neuromod run {run_dir.resolve().name}: the logged evaluation episodes, one "
            "sample per control period, laid end to end (see the episodes table)"
        ),
        identifier=str(uuid.uuid4()),
        session_start_time=_session_start(run_dir),
        experiment_description="Simulated closed-loop neuromodulation (neuromod); no raw LFP",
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

    table = TimeIntervals(
        name="episodes", description="which span of the timeline is which episode"
    )
    for col, desc in (
        ("controller", "controller name"),
        ("patient", "held-out patient id"),
        ("episode", "evaluation episode index"),
        ("first_t_s", "the first step's t_s in the run's log, s"),
        ("n_steps", "logged control periods"),
    ):
        table.add_column(name=col, description=desc)
    inter = TimeIntervals(
        name="interventions",
        description="control periods in which the safety shield changed the controller's command",
    )
    for col, desc in (
        ("controller", "controller name"),
        ("patient", "held-out patient id"),
        ("episode", "evaluation episode index"),
        ("step", "the step's index in its episode"),
        ("fallback", "why the shield fell back ('' where it did not)"),
        ("reasons", "every reason the command departed from the proposal, ';'-separated"),
        ("distance_ma", "|u* - u|, mA"),
    ):
        inter.add_column(name=col, description=desc)
    j = 0
    for ep in episodes:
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
    if len(inter) > 0:
        nwb.add_time_intervals(inter)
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
