"""How a replay's recording is opened: a RecordingSpec is plain data, so the recording can be
opened where its rows are built, in the replay's process or in its logging process
(heatviz.log_worker), and hold the same properties either way."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import rerun as rr

APPLICATION_ID = "heatviz"

# The recording goes to a file, not to a live viewer: large chunks compress better (about a third
# smaller for heatmaps of neighbouring steps) and cost fewer calls; nothing waits on a flush.
FILE_BATCHING = rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=5), flush_num_bytes=8 << 20,
                                      flush_num_rows=4096)


@dataclass(frozen=True)
class RecordingSpec:
    """A recording's id, its name in the viewer, and its properties (name -> the fields of an
    rr.AnyValues), e.g. what produced it."""

    recording_id: str
    name: str
    properties: tuple[tuple[str, dict[str, Any]], ...] = ()

    def open(self) -> tuple[rr.RecordingStream, rr.BinaryStream]:
        """A new recording stream with this id, name and properties, and the binary stream that
        encodes everything logged to it (read it once the recording is complete)."""
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, send_properties=False,
                                 batcher_config=FILE_BATCHING)
        stream = rec.binary_stream()
        # Wall-clock timelines would make two replays of the same inputs differ.
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.send_recording_name(self.name)
        for name, fields in self.properties:
            rec.send_property(name, rr.AnyValues(**fields))
        return rec, stream
