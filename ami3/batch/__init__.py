"""Batch runs over many observations: grouping, plans, provenance, locks, engines, reports.

``run_batch(run_config, BatchOptions(...))`` is what ``ami3 run`` calls; ``compare``
holds the product comparison behind ``ami3 compare``.
"""

from ami3.batch.engines import EngineSpec
from ami3.batch.grouping import ScienceGroup, make_groups
from ami3.batch.inventory import InputRecord, scan_inputs
from ami3.batch.lock import RunLock, RunLockedError
from ami3.batch.plan import BatchPlan, format_plan, make_plan
from ami3.batch.provenance import Provenance, product_status
from ami3.batch.report import ReportItem
from ami3.batch.runner import BatchOptions, BatchResult, run_batch

__all__ = ["BatchOptions", "BatchPlan", "BatchResult", "EngineSpec", "InputRecord",
           "Provenance", "ReportItem", "RunLock", "RunLockedError", "ScienceGroup",
           "format_plan", "make_groups", "make_plan", "product_status", "run_batch",
           "scan_inputs"]
