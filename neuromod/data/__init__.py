"""Recorded data in and out: read iEEG-BIDS and NWB recordings (:mod:`.recordings`), export a
run's logged episodes as iEEG-BIDS or NWB (:mod:`.export`). Needs the ``[data]`` extra
(``pip install 'neuromod[data]'``) only when a reader or writer runs; importing this package
needs numpy alone. docs/data.md has the conventions."""

from neuromod.data._extra import INSTALL, MissingExtraError
from neuromod.data.episodes import Episode, EpisodesError, load_episodes
from neuromod.data.export import (
    FORMATS,
    ExportError,
    ExportResult,
    default_out,
    export_bids,
    export_nwb,
    export_run,
)
from neuromod.data.recordings import (
    Recording,
    RecordingError,
    StimEvent,
    read_bids,
    read_nwb,
    read_recording,
)

__all__ = [
    "FORMATS",
    "INSTALL",
    "Episode",
    "EpisodesError",
    "ExportError",
    "ExportResult",
    "MissingExtraError",
    "Recording",
    "RecordingError",
    "StimEvent",
    "default_out",
    "export_bids",
    "export_nwb",
    "export_run",
    "load_episodes",
    "read_bids",
    "read_nwb",
    "read_recording",
]
