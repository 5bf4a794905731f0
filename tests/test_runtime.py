import resource
import sys

import numpy as np
import pytest

from rune.runtime import retain_freed_memory


def _allocate_and_free_8_mib() -> None:
    blocks = [np.ones(1 << 18, np.float32) for _ in range(8)]  # 8 blocks of 1 MiB
    del blocks


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc settings")
def test_freed_blocks_are_reused_without_fresh_page_faults() -> None:
    # By default glibc trims the freed top of its heap, and the next round faults in about
    # 2,000 fresh pages (measured: 20,160 faults over these 10 rounds).
    assert retain_freed_memory()
    _allocate_and_free_8_mib()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        _allocate_and_free_8_mib()
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < 200
