"""Run reports: what a batch run processed, skipped and failed, with timings.

Each run writes its own ``run-report-<UTC time>-<pid>.json`` (e.g.
``run-report-20260301T101500Z-4242.json``; kept, never overwritten) and a copy of it as
``run-report.json``, the latest run's. Apart from the times the content is deterministic.

```json
{"ami3_version": "0.1.0", "config": "...", "output_dir": "...", "engine": "local (2 jobs)",
 "started": "...", "finished": "...", "seconds": 12.3,
 "counts": {"processed": 10, "skipped": 2, "failed": 2},
 "processed": [{"kind": "exposure", "name": "a_calints.fits", "role": "science",
                "products": ["/out/a_oi.fits"], "seconds": 1.2},
               {"kind": "group", "name": "a_calints.fits", "calibrators": ["c_calints.fits"],
                "choice": "same pointing (+0.000\", +0.000\") within 0.05\": ...",
                "pointing": "matched", "summary": {"used": 1, "pointing": "MATCHED", ...}},
               ...],
 "skipped": [{"kind": "group", "name": "a_calints.fits", "reason": "up to date", ...}],
 "failed": [{"kind": "input", "name": "bad_calints.fits", "reason": "...", ...}]}
```
``kind`` is "input" (unusable before processing), "exposure" or "group". A group whose
product is UNCALIBRATED has ``"uncalibrated": "<reason>"``; the top-level
``"uncalibrated"`` lists them. ``"roles"`` has every input's role decision:
``{"file", "listed", "is_psf", "role", "why"}``, and a group's ``notes`` name the
calibrators not used because they are copies of the science file. A group's
``choice`` says why its calibrators were chosen and ``pointing`` how they match the science
pointing ("matched", "mismatched", "unknown"; see :mod:`ami3.batch.grouping`); its
``summary`` has what the product header says (``used``: NCALUSED, ``pointing``: CALPOINT).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ami3 import __version__
from ami3.datamodels.io import atomic_output, atomic_write_text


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
    #: why a group's product is UNCALIBRATED ("" when calibrated)
    uncalibrated: str = ""
    choice: str = ""
    pointing: str = ""

    @classmethod
    def unusable(cls, record) -> "ReportItem":
        """The item of an input that failed before processing (an unreadable or invalid file)."""
        return cls("input", record.name, "failed", reason=record.error or "", role=record.role)

    @classmethod
    def skipped(cls, task, reason: str) -> "ReportItem":
        """The item of a task skipped because its products are up to date (``reason``: why)."""
        cals = [Path(raw).name for raw, _ in task.inputs[1:]] if task.kind == "group" else []
        return cls(task.kind, task.name, "skipped", reason=reason, products=[task.product],
                   role=getattr(task, "role", "science"), calibrators=cals,
                   uncalibrated=getattr(task, "reason", ""))

    @classmethod
    def group_failed(cls, name: str, reason: str) -> "ReportItem":
        """The item of a science group that could not be formed or run."""
        return cls("group", name, "failed", reason=reason, role="science")

    @classmethod
    def from_result(cls, result, *, role: str = "science", calibrators: list[str] = (),
                    uncalibrated: str = "") -> "ReportItem":
        """The item of a task that ran: processed, or failed with the task's error."""
        summary = asdict(result.summary) if result.summary is not None else {}
        return cls(result.kind, result.name, "failed" if result.error else "processed",
                   reason=result.error or "", seconds=round(result.seconds, 3),
                   products=list(result.products), role=role, calibrators=list(calibrators),
                   notes=list(result.notes), summary=summary, uncalibrated=uncalibrated)

    def describe_choice(self, group) -> "ReportItem":
        """Record why the grouping chose this group's calibrators (a ScienceGroup)."""
        self.choice, self.pointing = group.choice, group.pointing
        return self

    def line(self) -> str:
        """``kind name: reason``, the name said once (reasons usually begin with it)."""
        if self.name in self.reason.split(":", 1)[0]:
            return f"{self.kind} {self.reason}"
        return f"{self.kind} {self.name}: {self.reason}"


def report_dict(result, cfg=None) -> dict[str, Any]:
    """The run report (``report.json``) of a BatchResult: version, engine, times, counts, the
    items by status, uncalibrated products and every input's role."""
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
    out["uncalibrated"] = [{"name": i.name, "reason": i.uncalibrated} for i in result.items
                           if i.uncalibrated and i.status != "failed"]
    out["roles"] = [role_entry(r) for r in getattr(result.plan, "records", [])]
    groups = {g.group.science.name: g.group for g in getattr(result.plan, "groups", [])}
    for entry in out["processed"] + out["skipped"] + out["failed"]:
        group = groups.get(entry["name"]) if entry["kind"] == "group" else None
        if group is not None and group.excluded:
            entry.setdefault("notes", []).extend(
                f"calibrator {n} not used: {why}" for n, why in group.excluded)
    return out


def role_entry(record) -> dict[str, Any]:
    """One input's role decision, as the report lists it."""
    return {"file": record.name, "listed": record.listed_role, "is_psf": record.is_psf,
            "role": record.role, "why": record.role_why}


def _item_dict(item: ReportItem) -> dict[str, Any]:
    d = asdict(item)
    del d["status"]
    return {k: v for k, v in d.items() if v not in ("", [], {}) or k in ("kind", "name")}


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t))


def write_report(path: Path, result, cfg=None) -> Path:
    """Write the JSON report atomically; returns its path."""
    text = json.dumps(report_dict(result, cfg), indent=2, default=str) + "\n"
    return atomic_write_text(path, text)


def run_report_name(latest: str, when: float | None = None, pid: int | None = None) -> str:
    """``run-report.json`` -> ``run-report-<UTC time>-<pid>.json``: one name per run."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if when is None else when))
    stem, dot, ext = latest.rpartition(".")
    return f"{stem}-{stamp}-{os.getpid() if pid is None else pid}{dot}{ext}"


def write_run_report(folder: Path, latest: str, result, cfg=None) -> Path:
    """Write this run's own report (kept: :func:`run_report_name`) and a copy of it as
    ``latest`` (replaced by each run); returns the run's own path."""
    name, n = run_report_name(latest), 1
    own = Path(folder) / name
    while own.exists():  # a second run of this process within the same second
        n += 1
        own = own.with_name(name.replace(".json", f"-{n}.json"))
    write_report(own, result, cfg)
    with atomic_output(Path(folder) / latest, overwrite=True) as tmp:
        shutil.copyfile(own, tmp)
    return own
