"""Small helpers shared by the benchmark scripts (no heavy imports)."""

from __future__ import annotations


def rss_mb() -> float:
    """Current resident set size, MB (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")
