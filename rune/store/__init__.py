"""The preference store: runs, segments, queries, leases, labels, metrics and events in SQLite.

with Store.open(run_dir) as store:
    query = store.claim_next(run_id, holder="tab-1")
    store.submit_label(query.id, "tab-1", "left", annotator="ada", source="human")
"""

from rune.store.records import (
    CHECK_KINDS,
    MAX_ANNOTATOR_LENGTH,
    PLANNED_CHECKS,
    RUN_STATUSES,
    AnsweredPair,
    CheckKind,
    Event,
    LabelledQuery,
    Metric,
    NewQuery,
    QueryCheck,
    Run,
    RunStatus,
    StoreError,
    clean_annotator,
)
from rune.store.schema import SCHEMA_VERSION
from rune.store.store import DEFAULT_BUSY_TIMEOUT, DEFAULT_LEASE_SECONDS, STORE_FILENAME, Store, store_path

__all__ = [
    "CHECK_KINDS",
    "DEFAULT_BUSY_TIMEOUT",
    "DEFAULT_LEASE_SECONDS",
    "MAX_ANNOTATOR_LENGTH",
    "PLANNED_CHECKS",
    "RUN_STATUSES",
    "SCHEMA_VERSION",
    "STORE_FILENAME",
    "AnsweredPair",
    "CheckKind",
    "Event",
    "LabelledQuery",
    "Metric",
    "NewQuery",
    "QueryCheck",
    "Run",
    "RunStatus",
    "Store",
    "StoreError",
    "clean_annotator",
    "store_path",
]
