"""Labelled recordings: what the dashboard records, how it is read back, and the datasets
made from it.

- ``store``: ripdash's own format (every column of the step table, ragged arrays
  included, the decision's observation bit-packed, a sha256 per finished episode): the
  writer, the reader, the integrity check, crash recovery.
- ``lerobot``: ``export_lerobot`` writes a recording as a LeRobotDataset v3.0 folder (fixed
  shapes only; the ragged data stays in the recording), ``read_lerobot`` reads one back.
- ``demos``: ``recorded_demonstrations`` turns recordings or an export into the
  ``Demonstrations`` that training and AdaRIP's fine-tune take.

It imports the loop's step table (``rip_core.loop.schema``) and the rooms below; the
dashboard (``app``) and the CLI write, replay and export recordings through it.
"""

from ..loop.schema import COLUMNS
from .demos import recorded_demonstrations, split_demonstrations, training_data
from .lerobot import CODEBASE_VERSION, LeRobotExportConfig, export_lerobot, is_lerobot_dataset, read_lerobot
from .store import (
    DERIVED_COLUMNS,
    FORMAT,
    FORMAT_V1,
    RecordingError,
    RecordingWriter,
    check_recording,
    consolidate_partial,
    list_episode_files,
    partial_frames,
    read_episode,
    read_recording,
    recording_info,
    recording_summary,
    recover_partials,
    row_observation,
    safe_child,
    trim_candidates,
)

__all__ = [
    "COLUMNS",
    "CODEBASE_VERSION",
    "DERIVED_COLUMNS",
    "FORMAT",
    "FORMAT_V1",
    "LeRobotExportConfig",
    "RecordingError",
    "RecordingWriter",
    "check_recording",
    "consolidate_partial",
    "export_lerobot",
    "is_lerobot_dataset",
    "list_episode_files",
    "partial_frames",
    "read_episode",
    "read_lerobot",
    "read_recording",
    "recorded_demonstrations",
    "split_demonstrations",
    "training_data",
    "recording_info",
    "recording_summary",
    "recover_partials",
    "row_observation",
    "safe_child",
    "trim_candidates",
]
