"""A hostile second process: `python -m tests.recorder.flooder HOST PORT SECONDS [RATE]` sends UDP
datagrams to a recorder for SECONDS, as fast as it can or paced at RATE a second in 1 ms
batches, then prints what it sent as JSON.

The mix: noise, frames with a flipped byte, lying length fields, payloads of the wrong size, unknown sources, 60 kB
datagrams, and valid anchor frames whose sequence numbers hop back and forth (the pattern
that would grow a naive loss bookkeeping without bound)."""

from __future__ import annotations

import json
import socket
import sys
import time

import numpy as np

from recorder.ingest import SEQUENCE_WINDOW
from recorder.wire import HEADER, encode, sealed

HUGE_BYTES = 60_000


def datagrams(rng: np.random.Generator) -> tuple[list[bytes], int]:
    """The repertoire, and how many of its datagrams are valid frames."""
    noise = [rng.bytes(int(n)) for n in rng.integers(0, 120, 400)]
    flipped = []
    for k in range(400):
        frame = bytearray(encode(1 + k % 4, k, k, (k, -k)))
        frame[int(rng.integers(0, len(frame)))] ^= int(rng.integers(1, 256))
        flipped.append(bytes(frame))
    lengths = rng.integers(17, 65536, 400)
    lying = [sealed(HEADER.pack(b"CQ", 1, 1 + k % 4, k, k, int(n)) + rng.bytes(16)) for k, n in enumerate(lengths)]
    wrong_size = [sealed(HEADER.pack(b"CQ", 1, 1 + k % 4, k, k, 8) + rng.bytes(8)) for k in range(100)]
    unknown = [sealed(HEADER.pack(b"CQ", 1, int(s), 0, 0, 16) + bytes(16)) for s in rng.integers(8, 256, 100)]
    huge = [rng.bytes(HUGE_BYTES) for _ in range(4)]
    base = 10**9
    hopping = [
        encode(1 + k % 4, base - (k // 2) * (SEQUENCE_WINDOW + 10) + (k % 2) * (SEQUENCE_WINDOW - 1), k, (k, k))
        for k in range(400)
    ]
    return noise + flipped + lying + wrong_size + unknown + huge + hopping, len(hopping)


def main() -> None:
    host, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    rate = float(sys.argv[4]) if len(sys.argv) > 4 else 0.0
    repertoire, valid = datagrams(np.random.default_rng(7))
    order = np.random.default_rng(8).permutation(len(repertoire))
    mix = [repertoire[i] for i in order]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = refused = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for blob in mix:
            if rate and sent % 64 == 0 and (ahead := start + sent / rate - time.perf_counter()) > 0:
                time.sleep(ahead)
            try:
                sock.sendto(blob, (host, port))
                sent += 1
            except OSError:  # the sender's own buffer is full: a flood does not wait
                refused += 1
    elapsed = time.perf_counter() - start
    print(
        json.dumps(
            {
                "sent": sent,
                "refused_by_own_kernel": refused,
                "seconds": elapsed,
                "rate": sent / elapsed,
                "valid_share": valid / len(mix),
            }
        )
    )


if __name__ == "__main__":
    main()
