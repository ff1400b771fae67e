"""``run-report.json``: what a batch run processed, skipped and failed, with timings.

```json
{"ami3_version": "0.1.0", "config": "...", "output_dir": "...", "engine": "local (2 jobs)",
 "started": "...", "finished": "...", "seconds": 12.3,
 "counts": {"processed": 10, "skipped": 2, "failed": 2},
 "processed": [{"kind": "exposure", "name": "a_calints.fits", "role": "science",
                "products": ["/out/a_oi.fits"], "seconds": 1.2}, ...],
 "skipped": [{"kind": "group", "name": "a_calints.fits", "reason": "up to date", ...}],
 "failed": [{"kind": "input", "name": "bad_calints.fits", "reason": "...", ...}]}
```
``kind`` is "input" (unusable before processing), "exposure" or "group".
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ami3 import __version__
from ami3.datamodels.io import atomic_output


@dataclass
class ReportItem:
    """One line of the report."""

    kind: str
    name: str
    status: str  # processed, skipped, failed
    reason: str = ""
    seconds: float = 0.0
    products: list[str] = field(default_factory=list)
    role: str = ""
    calibrators: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def unusable(cls, record) -> "ReportItem":
        return cls("input", record.name, "failed", reason=record.error or "", role=record.role)

    @classmethod
    def skipped(cls, task, reason: str) -> "ReportItem":
        cals = [Path(raw).name for raw, _ in task.inputs[1:]] if task.kind == "group" else []
        return cls(task.kind, task.name, "skipped", reason=reason, products=[task.product],
                   role=getattr(task, "role", "science"), calibrators=cals)

    @classmethod
    def group_failed(cls, name: str, reason: str) -> "ReportItem":
        return cls("group", name, "failed", reason=reason, role="science")

    @classmethod
    def from_result(cls, result, *, role: str = "science",
                    calibrators: list[str] = ()) -> "ReportItem":
        summary = asdict(result.summary) if result.summary is not None else {}
        return cls(result.kind, result.name, "failed" if result.error else "processed",
                   reason=result.error or "", seconds=round(result.seconds, 3),
                   products=list(result.products), role=role, calibrators=list(calibrators),
                   notes=list(result.notes), summary=summary)

    def line(self) -> str:
        return f"{self.kind} {self.name}: {self.reason}"


def report_dict(result, cfg=None) -> dict[str, Any]:
    finished = time.time()
    out: dict[str, Any] = {
        "ami3_version": __version__,
        "config": str(getattr(cfg, "source", "") or ""),
        "output_dir": str(result.plan.output_dir),
        "engine": result.engine,
        "started": _iso(finished - result.seconds),
        "finished": _iso(finished),
        "seconds": round(result.seconds, 3),
        "counts": {s: sum(i.status == s for i in result.items)
                   for s in ("processed", "skipped", "failed")},
    }
    for status in ("processed", "skipped", "failed"):
        out[status] = [_item_dict(i) for i in result.items if i.status == status]
    return out


def _item_dict(item: ReportItem) -> dict[str, Any]:
    d = asdict(item)
    del d["status"]
    return {k: v for k, v in d.items() if v not in ("", [], {}) or k in ("kind", "name")}


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t))


def write_report(path: Path, result, cfg=None) -> Path:
    """Write the JSON report atomically; returns its path."""
    text = json.dumps(report_dict(result, cfg), indent=2, default=str)
    with atomic_output(path, overwrite=True) as tmp:
        tmp.write_text(text + "\n")
    return path
