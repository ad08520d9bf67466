"""Recorded instruction replay: .lrec recordings of sessions, players, live replay sessions.

- :mod:`replay.format`: the .lrec file (docs/format.md, "Recordings (.lrec)"): reading with
  damage reports, within :class:`~replay.format.RecordingLimits`, and the frame writer;
- :mod:`replay.recorder`: export a session from a server's store, or record it live;
- :mod:`replay.player`: :class:`~replay.player.Player` (seek, play at 1/16x-16x, pause, step);
- :mod:`replay.live`: replay sessions whose audience watches one moment together;
- :mod:`replay.obfuscate`: the same recording with its words replaced, for bug reports;
- :mod:`replay.cli`: ``lattice record``, ``lattice replay``, ``lattice obfuscate``.
"""

from replay.format import Damage, Recording, RecordingError, RecordingLimits
from replay.player import Player, verify
from replay.recorder import Recorder, export_data_dir, export_store, record_live

__all__ = [
    "Damage",
    "Player",
    "Recorder",
    "Recording",
    "RecordingError",
    "RecordingLimits",
    "export_data_dir",
    "export_store",
    "record_live",
    "verify",
]
