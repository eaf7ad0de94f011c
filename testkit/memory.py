"""Memory of a running process, read from the kernel's accounting of it."""

from __future__ import annotations

import re
from pathlib import Path


def rss_kb(pid: int) -> int:
    """Resident set size of process `pid` now, in kB (Linux /proc)."""
    return int(re.search(r"VmRSS:\s+(\d+)", Path(f"/proc/{pid}/status").read_text()).group(1))
