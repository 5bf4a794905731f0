"""Labelled pairs as files: export a run, load a dataset for offline training, import one into a run.

The format follows the file name (the contract is in DESIGN.md):

- `.npz`, for training: `obs0`, `act0`, `obs1`, `act1` (float32, N x H x dim), `label` (float32, N:
  P[segment 1 preferred]), `true_return0`, `true_return1` (float32, N, NaN where unknown),
  `annotator`, `source` (str, N) and `meta` (a JSON string: task, segment_length, run_id,
  schema_version, created_at). Skipped queries are left out. Two extra keys, `true_reward0` and
  `true_reward1` (float32, N x H), keep the per-step ground truth so an import loses nothing a
  reward model can use; readers that only know the contract keys can ignore them.
- `.jsonl`, for reading and for other tools: one object per answered query, skips included, with
  the contract's fields (`query_id`, `session`, `segment0_id`, `segment1_id`, `choice`, `label`
  (null for a skip), `annotator`, `source`, `created_at`, `seconds`, `score`, `true_return0`,
  `true_return1`), plus `mean_pref`, `disagreement`, `run_id`, `task`, `schema_version`, and the
  segments themselves as nested lists: `obs0`, `act0`, `obs1`, `act1`, `true_reward0`,
  `true_reward1`. Carrying the segments makes a JSONL file self-contained: it loads into the same
  `PreferenceDataset` and imports like an NPZ, at several times the NPZ's size (prefer NPZ for
  large datasets). Unknown numbers are null.
- `.parquet`, for sharing (Hugging Face `datasets`, pandas, polars): the JSONL's records as rows,
  skips included, one column per field; the segments are fixed-size list columns (`obs0`: H lists
  of obs_dim float32, `true_reward0`: H float32, null where unknown), and the file's metadata holds
  the `DatasetMeta` as JSON under the key `rune` (task, segment length, run id, schema version,
  created at). Written and read through pyarrow.

Exports of a run carry, per label, the check it answered and its labeller's reliability
(`rune.reliability`): `check` (`overlap`, `repeat`, `gold`, or null/"" for a pair's first asking),
`copy_of` (the query a check asks again; JSONL and Parquet), `gold_label` (a gold pair's truth as
P[segment 1 preferred]; JSONL and Parquet), `annotator_eps`, `annotator_eps_low`,
`annotator_eps_high` (the labeller's estimated share of wrong answers and its 90% interval),
`annotator_weight` (their weight under `--reliability weight`) and
`annotator_excluded` (the operator excluded their labels from training; they are exported all the
same). NPZ holds `check`, the four `annotator_*` numbers and `annotator_excluded` as arrays beside
the contract's.
`rune fit-reward` leaves out the labels flagged `annotator_excluded`.

Neither format holds physics or task states, so an imported run's segments cannot be re-rendered:
their `physics` has zero columns and their task state is empty (`task_index` -1). They train a
reward model exactly as the originals do.

`schema_version` here is the dataset format's version (`DATASET_SCHEMA_VERSION`), not the store's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import functools
import json
import math
import sys
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, cast

import numpy as np

from rune.crowd import estimate_run
from rune.files import atomic_write
from rune.reliability import LabellerReliability
from rune.store import NewQuery, QueryCheck, Run, Store, StoreError, store_path
from rune.types import CHOICE_TO_LABEL, Choice, Label, Query, Segment, Source, TaskState

DATASET_SCHEMA_VERSION = 1
"""Version of the file formats above; a loader refuses files from a newer version."""

IMPORT_HOLDER = "import"
"""The holder recorded on imported labels (their annotator and source are kept)."""

_LABEL_TO_CHOICE: dict[float, Choice] = {v: c for c, v in CHOICE_TO_LABEL.items() if v is not None}
_NPZ_KEYS = (
    "obs0", "act0", "obs1", "act1", "label", "true_return0", "true_return1", "annotator", "source", "meta",
)  # fmt: skip
"""The keys DESIGN.md promises; `true_reward0` and `true_reward1` are optional on reading."""
_PARQUET_META_KEY = b"rune"
"""The Parquet file-metadata entry that holds the `DatasetMeta` as JSON."""
_SEGMENT_COLUMNS = ("obs0", "act0", "obs1", "act1", "true_reward0", "true_reward1")
"""The JSONL fields that hold a segment's arrays (fixed-size list columns in Parquet)."""
LABELLER_NUMBERS = ("annotator_eps", "annotator_eps_low", "annotator_eps_high", "annotator_weight")
"""An export's per-label numbers about its labeller's reliability (`_labeller_fields`)."""
_JSONL_KEYS = (
    "query_id", "session", "segment0_id", "segment1_id", "choice", "label", "annotator", "source",
    "created_at", "run_id", "task", "schema_version", "obs0", "act0", "obs1", "act1",
)  # fmt: skip


class DatasetError(Exception):
    """A dataset could not be written or read; the message is one line naming the problem and the fix."""


@dataclasses.dataclass(frozen=True)
class DatasetMeta:
    """Where a dataset came from."""

    task: str
    """Task of the segments, with its family prefix (`door-close-v3`, `gym:Hopper-v5`)."""
    segment_length: int
    """Steps per segment, H."""
    run_id: str
    """The run the labels were given in."""
    schema_version: int
    """Dataset format version, `DATASET_SCHEMA_VERSION` when written."""
    created_at: str
    """ISO 8601 UTC time the dataset was written (for JSONL: its newest label's time)."""


@dataclasses.dataclass(frozen=True)
class PreferenceDataset:
    """Labelled segment pairs as arrays, ready for Bradley-Terry reward training; no skips."""

    obs0: np.ndarray
    """Left segments' observations, (N, H, obs_dim) float32."""
    act0: np.ndarray
    """Left segments' actions, (N, H, act_dim) float32."""
    obs1: np.ndarray
    """Right segments' observations, (N, H, obs_dim) float32."""
    act1: np.ndarray
    """Right segments' actions, (N, H, act_dim) float32."""
    label: np.ndarray
    """P[segment 1 preferred]: 0.0, 0.5 or 1.0, (N,) float32."""
    true_return0: np.ndarray
    """Left segments' ground-truth returns, (N,) float32, NaN where unknown."""
    true_return1: np.ndarray
    """Right segments' ground-truth returns, (N,) float32, NaN where unknown."""
    true_reward0: np.ndarray
    """Left segments' per-step ground-truth rewards, (N, H) float32, NaN where unknown."""
    true_reward1: np.ndarray
    """Right segments' per-step ground-truth rewards, (N, H) float32, NaN where unknown."""
    annotator: np.ndarray
    """Who gave each label, (N,) str."""
    source: np.ndarray
    """`human` or `scripted` for each label, (N,) str."""
    meta: DatasetMeta
    """Where the labels came from."""

    def __post_init__(self) -> None:
        n = len(self.label)
        for name in ("obs0", "act0", "obs1", "act1"):
            array = getattr(self, name)
            if array.ndim != 3 or array.dtype != np.float32 or len(array) != n:
                raise ValueError(f"{name} must be ({n}, H, dim) float32, got {array.shape} {array.dtype}")
        if self.obs0.shape != self.obs1.shape or self.act0.shape != self.act1.shape:
            raise ValueError(
                f"left and right segments differ in shape: {self.obs0.shape} vs {self.obs1.shape}"
            )
        expected = dict.fromkeys(("label", "true_return0", "true_return1", "annotator", "source"), (n,))
        expected.update(true_reward0=self.obs0.shape[:2], true_reward1=self.obs0.shape[:2])
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")

    def __len__(self) -> int:
        return len(self.label)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every per-pair array by name, as the NPZ file holds them."""
        return {name: getattr(self, name) for name in _ARRAY_FIELDS}

    def take(self, index: np.ndarray | Sequence[int]) -> PreferenceDataset:
        """The pairs at `index`, as a dataset with the same meta."""
        return PreferenceDataset(
            **{name: array[index] for name, array in self.arrays().items()}, meta=self.meta
        )

    def iter_batches(self, batch_size: int, rng: np.random.Generator) -> Iterator[PreferenceDataset]:
        """One epoch of shuffled minibatches (the last one may be smaller)."""
        order = rng.permutation(len(self))
        for start in range(0, len(self), batch_size):
            yield self.take(order[start : start + batch_size])


_ARRAY_FIELDS = tuple(field.name for field in dataclasses.fields(PreferenceDataset) if field.name != "meta")


@dataclasses.dataclass(frozen=True)
class _Pair:
    """One answered query with its label and both segments: what each format holds per record."""

    query: Query
    label: Label
    segment0: Segment
    segment1: Segment
    labeller: dict[str, Any] = dataclasses.field(default_factory=dict)
    """What an export adds of the checks and the labeller's reliability (`_labeller_fields`);
    empty for a record read from a file."""


# Export.


def export_dataset(run_dir: Path, out: Path, run_id: str | None = None) -> int:
    """Write a run's answered queries to `out` (.npz, .jsonl or .parquet); returns how many were written.

    Args:
        run_dir: The run directory (or its store file).
        out: The file to write; its suffix picks the format. Written whole or not at all.
        run_id: The run to export; None picks the store's only run.

    Raises:
        StoreError: The store is missing, unreadable or newer than this code.
        DatasetError: Unknown suffix, nothing labelled yet, or `out` cannot be written.
    """
    write = _writer(Path(out))
    with Store.open(run_dir, create=False) as store:
        run = _pick_run(store, run_id)
        pairs = _read_pairs(store, run.id)
    if not pairs:
        raise DatasetError(
            f"run {run.id!r} has no labels yet: label queries in rune serve or train with a scripted teacher"
        )
    _check_shapes(pairs, f"run {run.id!r}")
    first = pairs[0].segment0
    now = datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")
    meta = DatasetMeta(first.task_state.task, first.length, run.id, DATASET_SCHEMA_VERSION, now)
    return write(pairs, meta, Path(out))


def _writer(out: Path) -> Callable[[list[_Pair], DatasetMeta, Path], int]:
    writers = {".npz": _write_npz, ".jsonl": _write_jsonl, ".parquet": _write_parquet}
    if out.suffix not in writers:
        raise DatasetError(
            f"cannot tell the format of {out}: name the output .npz (training), .jsonl (reading) "
            "or .parquet (sharing)"
        )
    return writers[out.suffix]


def _pick_run(store: Store, run_id: str | None) -> Run:
    runs = store.runs()
    found = ", ".join(run.id for run in runs) or "none"
    chosen = [run for run in runs if run.id == run_id] if run_id is not None else runs
    if run_id is not None and not chosen:
        raise DatasetError(f"no run {run_id!r} in {store.path}: the runs there are {found}")
    if len(chosen) != 1:
        raise DatasetError(
            f"{store.path} must hold exactly one run to export, it holds: {found}; pass run_id"
        )
    return chosen[0]


def _read_pairs(store: Store, run_id: str) -> list[_Pair]:
    """Every live label of the run, checks included, with its check and its labeller's reliability."""
    segment = functools.cache(store.get_segment)  # a segment is often in several queries
    checks = store.query_checks(run_id)
    reliability = estimate_run(store, run_id)
    return [
        _Pair(
            lq.query,
            lq.label,
            segment(lq.query.segment0_id),
            segment(lq.query.segment1_id),
            _labeller_fields(checks[lq.query.id], reliability.get(lq.label.annotator)),
        )
        for lq in store.labelled_queries(run_id, checks=True)
    ]


def _labeller_fields(check: QueryCheck, labeller: LabellerReliability | None) -> dict[str, Any]:
    """A label's check and its labeller's estimated reliability, as an export's extra fields.

    `check` is `overlap`, `repeat`, `gold` or None (the pair's first asking), `copy_of` the query
    it asks again; `gold_label` the known truth as P[segment 1 preferred] on this record's sides
    (a gold pair), else None; `annotator_eps` the labeller's estimated share of wrong answers with
    its 90% interval (`_low`, `_high`), `annotator_weight` their label weight under `--reliability
    weight`, `annotator_excluded` whether the operator excluded their labels from training.
    """
    truth = check.truth
    if truth is not None and check.swapped:
        truth = 1.0 - truth
    estimate = (
        [math.nan] * 4
        if labeller is None
        else [labeller.eps, labeller.eps_low, labeller.eps_high, labeller.weight]
    )
    return {
        "check": check.check,
        "copy_of": check.pair if check.check is not None else None,
        "gold_label": truth,
        **dict(zip(LABELLER_NUMBERS, (_finite(v) for v in estimate), strict=True)),
        "annotator_excluded": labeller is not None and labeller.excluded,
    }


def _check_shapes(pairs: list[_Pair], what: str) -> None:
    shapes = {(s.obs.shape, s.act.shape) for p in pairs for s in (p.segment0, p.segment1)}
    if len(shapes) != 1:
        raise DatasetError(
            f"{what} mixes segment shapes {sorted(shapes)}: they cannot be stacked into arrays"
        )


def _write_atomically(out: Path, write: Callable[[IO[bytes]], object]) -> None:
    """Write through a temporary file beside `out`, so a failed export leaves no half-written file."""

    def write_file(temporary: Path) -> None:
        with open(temporary, "wb") as file:
            write(file)

    try:
        atomic_write(out, write_file)
    except OSError as error:
        raise DatasetError(f"cannot write {out}: {error.strerror or error}: choose a writable path") from None


def _write_npz(pairs: list[_Pair], meta: DatasetMeta, out: Path) -> int:
    dataset = _to_dataset(pairs, meta)
    if not len(dataset):
        raise DatasetError(
            f"every label of run {meta.run_id!r} is a skip: nothing to train on (.jsonl keeps skips)"
        )
    kept = [p.labeller for p in pairs if p.label.value is not None]
    labeller = {
        **{name: np.array([_number(k[name]) for k in kept], np.float32) for name in LABELLER_NUMBERS},
        "check": np.array([k["check"] or "" for k in kept], np.str_),
        "annotator_excluded": np.array([k["annotator_excluded"] for k in kept], bool),
    }
    # Any: numpy's stubs mistake **arrays for its allow_pickle flag.
    arrays: dict[str, Any] = {
        **dataset.arrays(),
        **labeller,
        "meta": np.array(json.dumps(dataclasses.asdict(meta))),
    }
    _write_atomically(out, lambda file: np.savez(file, **arrays))
    return len(dataset)


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _scalar_fields(pair: _Pair, meta: DatasetMeta) -> dict[str, Any]:
    """A record's fields other than the segments' arrays, unknown numbers None."""
    query, label, s0, s1 = pair.query, pair.label, pair.segment0, pair.segment1
    return {
        "query_id": query.id,
        "session": query.session,
        "segment0_id": query.segment0_id,
        "segment1_id": query.segment1_id,
        "choice": label.choice,
        "label": label.value,
        "annotator": label.annotator,
        "source": label.source,
        "created_at": label.created_at,
        "seconds": _finite(label.seconds),
        "score": _finite(query.score),
        "mean_pref": _finite(query.mean_pref),
        "disagreement": _finite(query.disagreement),
        "true_return0": _finite(s0.true_return),
        "true_return1": _finite(s1.true_return),
        "run_id": meta.run_id,
        "task": meta.task,
        "schema_version": meta.schema_version,
        **pair.labeller,
    }


def _jsonl_record(pair: _Pair, meta: DatasetMeta) -> dict[str, Any]:
    s0, s1 = pair.segment0, pair.segment1
    return {
        **_scalar_fields(pair, meta),
        "obs0": s0.obs.tolist(),
        "act0": s0.act.tolist(),
        "obs1": s1.obs.tolist(),
        "act1": s1.act.tolist(),
        "true_reward0": [_finite(r) for r in s0.true_reward.tolist()],
        "true_reward1": [_finite(r) for r in s1.true_reward.tolist()],
    }


def _write_jsonl(pairs: list[_Pair], meta: DatasetMeta, out: Path) -> int:
    lines = [json.dumps(_jsonl_record(pair, meta), allow_nan=False) + "\n" for pair in pairs]
    _write_atomically(out, lambda file: file.write("".join(lines).encode("utf-8")))
    return len(lines)


def _write_parquet(pairs: list[_Pair], meta: DatasetMeta, out: Path) -> int:
    import pyarrow.parquet as pq

    table = _parquet_table(pairs, meta)
    _write_atomically(out, lambda file: pq.write_table(table, file))
    return len(pairs)


def _parquet_table(pairs: list[_Pair], meta: DatasetMeta) -> Any:
    """The JSONL's records as one column per field, segments as fixed-size lists, `meta` in the metadata."""
    import pyarrow as pa

    records = [_scalar_fields(pair, meta) for pair in pairs]
    # Numbers that may be unknown (None) are float64, as JSON's are; ids and counts int64.
    floats = (
        "label", "seconds", "score", "mean_pref", "disagreement", "true_return0", "true_return1",
        "gold_label", *LABELLER_NUMBERS,
    )  # fmt: skip
    types = {**dict.fromkeys(floats, pa.float64()), "copy_of": pa.int64(), "check": pa.string()}
    arrays = {name: pa.array([r[name] for r in records], type=types.get(name)) for name in records[0]}
    for name in _SEGMENT_COLUMNS:  # obs0 is segment0.obs, true_reward1 is segment1.true_reward
        segments = [(p.segment0, p.segment1)[int(name[-1])] for p in pairs]
        arrays[name] = _fixed_size_lists(np.stack([getattr(s, name[:-1]) for s in segments]))
    schema_meta = {_PARQUET_META_KEY: json.dumps(dataclasses.asdict(meta)).encode()}
    return pa.table(arrays).replace_schema_metadata(schema_meta)


def _fixed_size_lists(array: np.ndarray) -> Any:
    """An (N, H) or (N, H, dim) float32 array as a column of fixed-size lists; NaN becomes null."""
    import pyarrow as pa

    flat = array.reshape(-1)
    column = pa.array(flat, mask=np.isnan(flat))
    for size in reversed(array.shape[1:]):
        column = pa.FixedSizeListArray.from_arrays(column, size)
    return column


# Loading.


def load_dataset(path: Path, drop_excluded: bool = False) -> PreferenceDataset:
    """Read a dataset written by `export_dataset` (either format) for offline reward training.

    Args:
        path: The file.
        drop_excluded: Leave out the labels flagged `annotator_excluded` (the operator excluded
            their labeller from training), as training in the run did.

    Raises:
        DatasetError: The file is missing, of an unknown format, malformed, or from a newer rune,
            or (with `drop_excluded`) every label in it is excluded.
    """
    path = _dataset_path(path)
    if path.suffix == ".npz":
        dataset, excluded = _read_npz(path)
    else:
        meta, pairs = _read_parquet(path) if path.suffix == ".parquet" else _read_jsonl(path)
        dataset = _to_dataset(pairs, meta)
        excluded = np.array([p.labeller.get("annotator_excluded") is True for p in pairs], bool)
        excluded = excluded[np.array([p.label.value is not None for p in pairs], bool)]
    if not drop_excluded or not excluded.any():
        return dataset
    if excluded.all():
        raise DatasetError(f"every label in {path} is of an excluded labeller: nothing is left to train on")
    return dataset.take(np.flatnonzero(~excluded))


def _dataset_path(path: Path) -> Path:
    path = Path(path)
    if path.suffix not in (".npz", ".jsonl", ".parquet"):
        raise DatasetError(
            f"cannot tell the format of {path}: rune reads the .npz, .jsonl or .parquet files of rune export"
        )
    if not path.is_file():
        raise DatasetError(f"no dataset at {path}: check the path")
    return path


def _to_dataset(pairs: list[_Pair], meta: DatasetMeta) -> PreferenceDataset:
    """The pairs that are not skips, stacked; `pairs` is not empty and its segments share shapes."""
    kept = [p for p in pairs if p.label.value is not None]
    obs_shape, act_shape = pairs[0].segment0.obs.shape, pairs[0].segment0.act.shape

    def column(get: Callable[[_Pair], Any], dtype: Any, shape: tuple[int, ...] = ()) -> np.ndarray:
        return np.array([get(p) for p in kept], dtype=dtype).reshape(len(kept), *shape)

    return PreferenceDataset(
        obs0=column(lambda p: p.segment0.obs, np.float32, obs_shape),
        act0=column(lambda p: p.segment0.act, np.float32, act_shape),
        obs1=column(lambda p: p.segment1.obs, np.float32, obs_shape),
        act1=column(lambda p: p.segment1.act, np.float32, act_shape),
        label=column(lambda p: p.label.value, np.float32),
        true_return0=column(lambda p: p.segment0.true_return, np.float32),
        true_return1=column(lambda p: p.segment1.true_return, np.float32),
        true_reward0=column(lambda p: p.segment0.true_reward, np.float32, obs_shape[:1]),
        true_reward1=column(lambda p: p.segment1.true_reward, np.float32, obs_shape[:1]),
        annotator=column(lambda p: p.label.annotator, np.str_),
        source=column(lambda p: p.label.source, np.str_),
        meta=meta,
    )


def _parse_meta(fields: dict[str, Any], where: Path) -> DatasetMeta:
    meta = DatasetMeta(
        task=str(fields["task"]),
        segment_length=int(fields["segment_length"]),
        run_id=str(fields["run_id"]),
        schema_version=int(fields["schema_version"]),
        created_at=str(fields["created_at"]),
    )
    if meta.schema_version > DATASET_SCHEMA_VERSION:
        raise DatasetError(
            f"{where} has dataset schema version {meta.schema_version}, newer than this rune's "
            f"{DATASET_SCHEMA_VERSION}: upgrade rune-hitl to read it"
        )
    return meta


def _malformed(where: str, error: Exception) -> DatasetError:
    problem = f"missing {error}" if isinstance(error, KeyError) else str(error).splitlines()[0]
    return DatasetError(f"{where} is malformed ({problem}): is it a file written by rune export?")


_NPZ_ERRORS = (OSError, EOFError, zipfile.BadZipFile, KeyError, TypeError, ValueError, IndexError)


def _read_npz(path: Path) -> tuple[PreferenceDataset, np.ndarray]:
    """The file's dataset, and which of its labels are of an excluded labeller, (N,) bool."""
    try:
        # An .npz is a zip archive; anything else would reach np.load's pickle and .npy paths.
        if not zipfile.is_zipfile(path):
            raise ValueError("not an .npz archive")
        with np.load(path, allow_pickle=False) as loaded:
            arrays = {key: loaded[key] for key in loaded.files}
        missing = [key for key in _NPZ_KEYS if key not in arrays]
        if missing:
            raise ValueError(f"no arrays {', '.join(missing)}")
        for name in ("annotator", "source"):
            if arrays[name].dtype.kind != "U":  # numbers would be stored as their digits
                raise ValueError(f"{name} must be strings, got {arrays[name].dtype}")
        meta = _parse_meta(json.loads(str(arrays["meta"])), path)
        unknown = np.full((len(arrays["label"]), meta.segment_length), np.nan)
        floats = [name for name in _ARRAY_FIELDS if name not in ("annotator", "source")]
        return PreferenceDataset(
            **{name: np.asarray(arrays.get(name, unknown), np.float32) for name in floats},
            annotator=np.asarray(arrays["annotator"], np.str_),
            source=np.asarray(arrays["source"], np.str_),
            meta=meta,
        ), np.asarray(arrays.get("annotator_excluded", np.zeros(len(arrays["label"]), bool)), bool)
    except _NPZ_ERRORS as error:
        raise _malformed(str(path), error) from None


def _read_jsonl(path: Path) -> tuple[DatasetMeta, list[_Pair]]:
    try:
        lines = [
            (n, line)
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
            if line.strip()
        ]
    except (OSError, UnicodeDecodeError) as error:
        raise _malformed(str(path), error) from None
    if not lines:
        raise DatasetError(f"{path} holds no labelled pairs: export a run that has labels")
    pairs: list[_Pair] = []
    meta: DatasetMeta | None = None
    for number, line in lines:
        try:
            record = json.loads(line)
            pairs.append(_jsonl_pair(record))
            # Every record repeats the run's fields; the first one speaks for the file.
            meta = meta or _parse_meta(
                {**record, "segment_length": len(record["obs0"]), "created_at": ""}, path
            )
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as error:
            raise _malformed(f"{path} line {number}", error) from None
        except RecursionError:
            raise DatasetError(
                f"{path} line {number} is nested too deeply to be a dataset: pass a file `rune export` wrote"
            ) from None
    assert meta is not None
    _check_shapes(pairs, str(path))
    return dataclasses.replace(meta, created_at=max(pair.label.created_at for pair in pairs)), pairs


def _read_parquet(path: Path) -> tuple[DatasetMeta, list[_Pair]]:
    """A Parquet file's rows as records, checked as a JSONL file's are; the file's meta if it has it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as error:
        raise _malformed(str(path), error) from None
    if table.num_rows == 0:
        raise DatasetError(f"{path} holds no labelled pairs: export a run that has labels")
    missing = [key for key in _JSONL_KEYS if key not in table.column_names]
    if missing:
        raise _malformed(str(path), KeyError(", ".join(missing)))
    try:
        names = table.column_names
        scalars = {name: table.column(name).to_pylist() for name in names if name not in _SEGMENT_COLUMNS}
        arrays = {
            name: _segment_arrays(table.column(name), table.num_rows)
            for name in _SEGMENT_COLUMNS
            if name in table.column_names
        }
    except (ValueError, TypeError, pa.ArrowException) as error:
        raise _malformed(str(path), error) from None
    pairs: list[_Pair] = []
    for row in range(table.num_rows):
        record = {name: values[row] for name, values in (*scalars.items(), *arrays.items())}
        try:
            pairs.append(_jsonl_pair(record))
        except (KeyError, TypeError, ValueError, OverflowError) as error:
            raise _malformed(f"{path} row {row}", error) from None
    _check_shapes(pairs, str(path))
    return _parquet_meta(table, scalars, pairs, path), pairs


def _segment_arrays(column: Any, rows: int) -> np.ndarray:
    """A column of (nested) lists of numbers as one float32 array, (rows, H) or (rows, H, dim)."""
    import pyarrow as pa

    column = column.combine_chunks()
    shape, values = [rows], column
    while pa.types.is_fixed_size_list(values.type) and values.null_count == 0:
        shape.append(values.type.list_size)
        values = values.flatten()
    if len(shape) == 1 or pa.types.is_nested(values.type):  # not fixed-size lists all the way
        return np.array(column.to_pylist(), np.float64).astype(np.float32)
    return np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(shape)


def _parquet_meta(table: Any, scalars: dict[str, list[Any]], pairs: list[_Pair], path: Path) -> DatasetMeta:
    """The file's own `DatasetMeta`, or (a file rewritten without it) the first row's, as for JSONL."""
    stored = (table.schema.metadata or {}).get(_PARQUET_META_KEY)
    try:
        if stored is not None:
            return _parse_meta(json.loads(stored), path)
    except (KeyError, TypeError, ValueError) as error:
        raise _malformed(f"{path}'s metadata", error) from None
    first = {name: values[0] for name, values in scalars.items()}
    meta = _parse_meta({**first, "segment_length": pairs[0].segment0.length, "created_at": ""}, path)
    return dataclasses.replace(meta, created_at=max(pair.label.created_at for pair in pairs))


def _sqlite_int(value: Any, name: str) -> int:
    """`value` as an integer SQLite can store (64 bits, signed)."""
    number = int(value)
    if not -(2**63) <= number < 2**63:
        raise OverflowError(f"{name} {number} does not fit in 64 bits")
    return number


def _number(value: Any) -> float:
    return math.nan if value is None else float(value)


MAX_LABEL_SECONDS = 30 * 24 * 3600.0
"""Most seconds an imported label may have taken: longer than any pair stays on a screen."""

_RANGES = {"seconds": (0.0, MAX_LABEL_SECONDS), "mean_pref": (0.0, 1.0), "disagreement": (0.0, 1.0)}
"""Where an imported record's numbers must lie (NaN, or a missing value, is unknown and allowed)."""


def _bounded(record: dict[str, Any], name: str, default: float = math.nan) -> float:
    """`record[name]` as a float within `_RANGES` (or any finite number), NaN if unknown."""
    number = _number(record.get(name, default))
    low, high = _RANGES.get(name, (-math.inf, math.inf))
    if not math.isnan(number) and not (low <= number <= high and math.isfinite(number)):
        raise ValueError(f"{name} must lie in [{low:g}, {high:g}] or be null, got {record[name]!r}")
    return number


def _text(value: Any, name: str) -> str:
    """`value` if it is a string; anything else (a number, an object) is refused, never stored as its repr."""
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {type(value).__name__} {json.dumps(value)[:40]}")
    return value


def _unrenderable_segment(task: str, obs: Any, act: Any, true_reward: Any | None) -> Segment:
    """A segment from a file: arrays as given, no physics or task state to replay it with."""
    obs, act = np.asarray(obs, np.float32), np.asarray(act, np.float32)
    rewards = np.full(len(obs), math.nan) if true_reward is None else true_reward
    empty = TaskState(task, -1, np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0))
    return Segment(
        obs=obs,
        act=act,
        true_reward=np.array([math.nan if r is None else r for r in rewards], np.float32),
        physics=np.zeros((len(obs), 0)),
        task_state=empty,
        episode=-1,
        start=0,
    )


def _jsonl_pair(record: dict[str, Any]) -> _Pair:
    missing = [key for key in _JSONL_KEYS if key not in record]
    if missing:
        raise KeyError(", ".join(missing))
    choice = record["choice"]
    if record["label"] != CHOICE_TO_LABEL.get(choice):
        raise ValueError(f"label {record['label']} does not match choice {choice!r}")

    def segment(k: int) -> Segment:
        return _unrenderable_segment(
            str(record["task"]), record[f"obs{k}"], record[f"act{k}"], record.get(f"true_reward{k}")
        )

    query = Query(
        id=_sqlite_int(record["query_id"], "query_id"),
        run_id=str(record["run_id"]),
        session=_sqlite_int(record["session"], "session"),
        segment0_id=_sqlite_int(record["segment0_id"], "segment0_id"),
        segment1_id=_sqlite_int(record["segment1_id"], "segment1_id"),
        score=_bounded(record, "score"),
        mean_pref=_bounded(record, "mean_pref", 0.5),
        disagreement=_bounded(record, "disagreement", 0.0),
        status="answered",
    )
    label = Label(
        query_id=query.id,
        choice=choice,
        annotator=_text(record["annotator"], "annotator"),
        source=record["source"],
        created_at=str(record["created_at"]),
        seconds=_bounded(record, "seconds"),
    )
    excluded = {"annotator_excluded": record.get("annotator_excluded") is True}
    return _Pair(query, label, segment(0), segment(1), excluded)


def _npz_pair(dataset: PreferenceDataset, i: int) -> _Pair:
    """Row `i` of an NPZ as a record; an NPZ keeps no ids, sessions or timings, so rows are numbered."""

    def segment(k: int) -> Segment:
        obs, act, rewards = (getattr(dataset, f"{name}{k}")[i] for name in ("obs", "act", "true_reward"))
        return _unrenderable_segment(dataset.meta.task, obs, act, rewards)

    query = Query(
        id=i,
        run_id=dataset.meta.run_id,
        session=0,
        segment0_id=2 * i,
        segment1_id=2 * i + 1,
        score=math.nan,
        mean_pref=0.5,
        disagreement=0.0,
        status="answered",
    )
    label_value = float(dataset.label[i])
    if label_value not in _LABEL_TO_CHOICE:
        raise ValueError(f"label must be 0, 0.5 or 1, got {label_value}")
    label = Label(
        query_id=i,
        choice=_LABEL_TO_CHOICE[label_value],
        annotator=str(dataset.annotator[i]),
        source=cast(Source, str(dataset.source[i])),  # Label checks it
        created_at=dataset.meta.created_at,
        seconds=math.nan,
    )
    return _Pair(query, label, segment(0), segment(1))


def _read_records(path: Path) -> tuple[DatasetMeta, list[_Pair]]:
    """A dataset file's records for an import, JSONL skips included."""
    path = _dataset_path(path)
    if path.suffix == ".jsonl":
        return _read_jsonl(path)
    if path.suffix == ".parquet":
        return _read_parquet(path)
    dataset, _ = _read_npz(path)
    try:
        pairs = [_npz_pair(dataset, i) for i in range(len(dataset))]
    except ValueError as error:
        raise _malformed(str(path), error) from None
    if not pairs:
        raise DatasetError(f"{path} holds no labelled pairs: export a run that has labels")
    return dataset.meta, pairs


# Import.


def import_dataset(path: Path, run_dir: Path, run_id: str | None = None) -> int:
    """Seed a run in `run_dir` with a dataset's segments, queries and labels; returns how many labels.

    The file is read and checked whole before the store is touched, and everything is written in
    one transaction, so a refused import changes nothing. Imported sessions are closed: their labels
    are final, and a trainer resuming the run asks its next queries in `last_session + 1`.

    Args:
        path: A file written by `export_dataset`.
        run_dir: The run directory to seed (created if missing).
        run_id: The run to create or seed; None keeps the dataset's run id.

    Raises:
        DatasetError: The file is unreadable or malformed, or the run already has labels.
        StoreError: The store is unusable.
    """
    meta, pairs = _read_records(Path(path))
    run_id = meta.run_id if run_id is None else run_id
    created = [p for p in (Path(run_dir), store_path(run_dir)) if not p.exists()]
    try:
        with Store.open(run_dir) as store, store.transaction():
            _prepare_run(store, run_id, meta, Path(path))
            _write_pairs(store, run_id, pairs)
            store.add_event(run_id, "import", f"imported {_count(len(pairs), 'label')} from {path}")
    except BaseException:
        _remove_created(created)  # a refused import leaves nothing behind it did not find
        raise
    return len(pairs)


def _remove_created(paths: list[Path]) -> None:
    """Remove the store (with its WAL files) and the directory an import created, newest first."""
    for path in reversed(paths):
        if path.is_dir():
            with contextlib.suppress(OSError):
                path.rmdir()  # only if empty: it held nothing but the removed store
        else:
            for part in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
                part.unlink(missing_ok=True)


def _prepare_run(store: Store, run_id: str, meta: DatasetMeta, path: Path) -> None:
    if store.get_run(run_id) is None:
        config = {"task": meta.task, "segment_length": meta.segment_length, "imported_from": str(path)}
        store.create_run(run_id, config)
    elif (count := store.count_labels(run_id)) > 0:
        labels = _count(count, "label")
        raise DatasetError(
            f"{store.path} already has {labels} for run {run_id!r}: import into a new run directory"
        )


def _write_pairs(store: Store, run_id: str, pairs: list[_Pair]) -> None:
    stored: dict[int, int] = {}  # the file's segment id -> the store's

    def segment_id(file_id: int, segment: Segment) -> int:
        if file_id not in stored:
            stored[file_id] = store.add_segment(run_id, segment)
        return stored[file_id]

    for pair in pairs:
        query = pair.query
        new = NewQuery(
            segment_id(query.segment0_id, pair.segment0),
            segment_id(query.segment1_id, pair.segment1),
            query.score,
            query.mean_pref,
            query.disagreement,
        )
        [query_id] = store.add_queries(run_id, query.session, [new])
        store.record_label(dataclasses.replace(pair.label, query_id=query_id), IMPORT_HOLDER)
    for session in sorted({pair.query.session for pair in pairs}):
        store.close_session(run_id, session)


# Command-line entry points.


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def run_command(command: str, action: Callable[[], str], errors: tuple[type[Exception], ...] = ()) -> int:
    """Print `action()`'s line and return 0, or print `rune COMMAND: error: ...` and return 1 for a
    store, dataset or file error, or one of `errors` (each is one line that names the fix)."""
    try:
        message = action()
    except (StoreError, DatasetError, *errors) as error:  # type: ignore[misc]  # mypy reads no starred tuple
        print(f"rune {command}: error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"rune {command}: error: {error.strerror or error}: {error.filename or ''}", file=sys.stderr)
        return 1
    print(message)
    return 0


def export_main(run_dir: Path, out: Path) -> int:
    """`rune export RUN_DIR --out FILE`: 0 on success, else 1 with a one-line error on stderr."""
    return run_command(
        "export", lambda: f"wrote {_count(export_dataset(run_dir, out), 'labelled pair')} to {out}"
    )


def import_main(path: Path, run_dir: Path) -> int:
    """`rune import FILE --run-dir DIR`: 0 on success, else 1 with a one-line error on stderr."""
    return run_command(
        "import", lambda: f"imported {_count(import_dataset(path, run_dir), 'label')} into {run_dir}"
    )
