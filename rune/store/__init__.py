"""The preference store: runs, segments, queries, leases, labels, metrics and events in SQLite.

with Store.open(run_dir) as store:
    query = store.claim_next(run_id, holder="tab-1")
    store.submit_label(query.id, "tab-1", "left", annotator="ada", source="human")
"""

from rune.store.records import (
    MAX_ANNOTATOR_LENGTH,
    RUN_STATUSES,
    AnsweredPair,
    Event,
    LabelledQuery,
    Metric,
    NewQuery,
    Run,
    RunStatus,
    StoreError,
    clean_annotator,
)
from rune.store.schema import SCHEMA_VERSION
from rune.store.store import DEFAULT_BUSY_TIMEOUT, DEFAULT_LEASE_SECONDS, STORE_FILENAME, Store, store_path

__all__ = [
    "DEFAULT_BUSY_TIMEOUT",
    "DEFAULT_LEASE_SECONDS",
    "MAX_ANNOTATOR_LENGTH",
    "RUN_STATUSES",
    "SCHEMA_VERSION",
    "STORE_FILENAME",
    "AnsweredPair",
    "Event",
    "LabelledQuery",
    "Metric",
    "NewQuery",
    "Run",
    "RunStatus",
    "Store",
    "StoreError",
    "clean_annotator",
    "store_path",
]
