"""Atomic writes: a killed write's temporary file goes with the next write of the same target."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from store_writer import label_until_empty, make_segment
from test_app import make_run

from rune.dataset import export_main
from rune.files import atomic_write
from rune.store import Store

KILLED_WRITER = """
import sys, time
from pathlib import Path
from rune.files import atomic_write

def write(tmp):
    tmp.write_bytes(b"x" * 1_000_000)
    print("writing", flush=True)
    time.sleep(60)

atomic_write(Path(sys.argv[1]), write)
"""


def _temporaries(target: Path) -> list[Path]:
    return sorted(p for p in target.parent.iterdir() if p.name.startswith(f".{target.name}."))


def _killed_write(target: Path) -> None:
    """Leave what a write of `target` killed halfway leaves: its temporary file."""
    writer = subprocess.Popen(
        [sys.executable, "-c", KILLED_WRITER, str(target)], stdout=subprocess.PIPE, text=True
    )
    assert writer.stdout is not None and writer.stdout.readline() == "writing\n"
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    assert len(_temporaries(target)) == 1


def test_the_next_export_to_a_target_removes_a_killed_writes_temporary_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    run_dir = tmp_path / "run"
    make_run(run_dir, [make_segment(rng) for _ in range(3)], 2, "oracle")
    with Store.open(run_dir) as store:
        label_until_empty(store, run_dir.name, "oracle")
    target = tmp_path / "labels.jsonl"
    _killed_write(target)
    assert export_main(run_dir, target) == 0
    assert target.exists() and _temporaries(target) == []


def test_a_live_writers_temporary_file_is_left_alone(tmp_path: Path) -> None:
    target = tmp_path / "clip.mp4"
    started, finish = threading.Event(), threading.Event()

    def slow(tmp: Path) -> None:
        tmp.write_bytes(b"slow")
        started.set()
        finish.wait(10)

    writer = threading.Thread(target=atomic_write, args=(target, slow))
    writer.start()
    started.wait(10)
    atomic_write(target, lambda tmp: tmp.write_bytes(b"fast"))  # the same target, meanwhile
    assert target.read_bytes() == b"fast" and len(_temporaries(target)) == 1
    finish.set()
    writer.join()
    assert target.read_bytes() == b"slow" and _temporaries(target) == []


def test_a_write_by_another_live_process_is_left_alone(tmp_path: Path) -> None:
    target = tmp_path / "checkpoint.pt"
    other = tmp_path / f".{target.name}.{os.getppid()}.abcdefgh.tmp"  # a live process's, by its pid
    other.write_bytes(b"")
    stale = tmp_path / f".{target.name}.{_dead_pid()}.abcdefgh.tmp"
    stale.write_bytes(b"")
    atomic_write(target, lambda tmp: tmp.write_bytes(b"ok"))
    assert other.exists() and not stale.exists()


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    time.sleep(0.1)
    return process.pid
