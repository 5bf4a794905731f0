"""Model files that leave the app: tensors as safetensors, with a JSON record in the same file.

A file holds named tensors (float32) and, in the safetensors header's metadata under the key
`rune`, one JSON object describing them: `format` (what the file is: `rune-reward`,
`rune-policy`), `format_version`, and whatever its writer needs to rebuild the model (sizes,
activation, observation normalisation) and to say where it came from (task, labels, accuracy).
Any safetensors reader gets both without this package:

    from safetensors import safe_open
    with safe_open("reward.safetensors", "np") as f:
        record = json.loads(f.metadata()["rune"])
        tensors = {name: f.get_tensor(name) for name in f.keys()}

Safetensors holds only raw numbers and a JSON header, so reading a file runs no code from it (no
pickle, unlike `torch.load`). One file rather than weights beside a JSON file: the description
cannot be separated from, or mismatched with, the weights it describes.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch

from rune.files import atomic_write

METADATA_KEY = "rune"
"""The safetensors metadata entry that holds the JSON record."""

SUFFIX = ".safetensors"
"""The file name ending rune writes and asks for."""


class WeightsFileError(ValueError):
    """A model file that cannot be written or read; the message is one line naming the fix."""


@dataclasses.dataclass(frozen=True)
class WeightsFile:
    """What one model file holds."""

    tensors: dict[str, torch.Tensor]
    """The named tensors, on the CPU."""
    record: dict[str, Any]
    """The JSON record, `format` and `format_version` included."""


def check_suffix(path: Path, what: str) -> None:
    """Refuse an output path not ending in `.safetensors`, so no file's name says it is a pickle."""
    if Path(path).suffix != SUFFIX:
        raise WeightsFileError(f"name the {what} file {Path(path).with_suffix(SUFFIX).name}, not {path}")


def save_weights(path: Path, tensors: dict[str, torch.Tensor], record: dict[str, Any]) -> None:
    """Write `tensors` and `record` (JSON-ready, with `format` and `format_version`) atomically.

    Raises:
        OSError: The file cannot be written.
    """
    from safetensors.torch import save

    data = save(
        {name: tensor.detach().to("cpu", torch.float32).contiguous() for name, tensor in tensors.items()},
        metadata={METADATA_KEY: json.dumps(record, allow_nan=False)},
    )
    atomic_write(Path(path), lambda tmp: tmp.write_bytes(data))


def load_weights(path: Path, fmt: str, version: int) -> WeightsFile:
    """Read a file written by `save_weights` whose record says `format` `fmt`, version at most `version`.

    Raises:
        WeightsFileError: Missing, not safetensors, without a rune record, another format, or
            written by a newer rune; the message names the file.
    """
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise WeightsFileError(f"no file at {path}: check the path")
    try:
        with safe_open(str(path), framework="pt") as file:
            metadata = file.metadata() or {}
            tensors = {name: file.get_tensor(name) for name in file.keys()}  # noqa: SIM118 (no __iter__)
    except (SafetensorError, OSError, ValueError) as error:
        raise WeightsFileError(f"{path} is not a safetensors file ({_first_line(error)})") from None
    try:
        record = json.loads(metadata[METADATA_KEY])
        found, found_version = record["format"], int(record["format_version"])
    except (KeyError, TypeError, ValueError) as error:
        raise WeightsFileError(
            f"{path} has no rune record in its metadata ({_first_line(error)}): was it written by rune?"
        ) from None
    if found != fmt:
        raise WeightsFileError(f"{path} is a {found} file, not a {fmt} file")
    if found_version > version:
        raise WeightsFileError(
            f"{path} is {fmt} version {found_version}, newer than this rune's {version}: upgrade rune-hitl"
        )
    return WeightsFile(tensors, record)


def known_fields(cls: type, record: dict[str, Any]) -> dict[str, Any]:
    """The entries of `record` that are fields of the dataclass `cls` (newer files may have more)."""
    names = {field.name for field in dataclasses.fields(cls)}
    return {key: value for key, value in record.items() if key in names}


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__
