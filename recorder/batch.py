"""Messages of a log taken a batch at a time (a chunk, or a run of salvaged messages): their data
side by side in one buffer, so the reader can decode a batch's messages of one layout at once."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

BATCH = 8192  # messages decoded together: enough to make numpy's per-call cost small, few enough to stay small


@dataclass(frozen=True)
class MessageBatch:
    """Messages in file order: each one's channel id, log time, and where its data lies in `buffer`."""

    buffer: bytes
    channels: np.ndarray  # int64, one per message
    starts: np.ndarray  # int64 offsets into buffer
    lengths: np.ndarray  # int64 byte counts
    log_times: np.ndarray  # int64 ns, the message records' log time

    def __len__(self) -> int:
        return len(self.channels)

    def messages(self) -> Iterator[tuple[int, bytes]]:
        """(channel id, data) of each message, in order."""
        for channel, start, length in zip(self.channels.tolist(), self.starts.tolist(), self.lengths.tolist()):
            yield channel, self.buffer[start : start + length]

    @classmethod
    def joined(cls, messages: list[tuple[int, int, bytes]]) -> MessageBatch:
        """A batch of (channel id, log time, data) messages given one by one."""
        lengths = np.array([len(data) for _, _, data in messages], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        channels = np.array([channel for channel, _, _ in messages], dtype=np.int64)
        log_times = np.array([t for _, t, _ in messages], dtype=np.int64)
        return cls(b"".join(data for _, _, data in messages), channels, starts, lengths, log_times)

    @classmethod
    def merged(cls, batches: list[MessageBatch]) -> MessageBatch:
        """One batch of several, in their order."""
        shifts = np.cumsum([0] + [len(b.buffer) for b in batches[:-1]])
        return cls(
            b"".join(b.buffer for b in batches),
            np.concatenate([b.channels for b in batches]),
            np.concatenate([b.starts + shift for b, shift in zip(batches, shifts.tolist())]),
            np.concatenate([b.lengths for b in batches]),
            np.concatenate([b.log_times for b in batches]),
        )
