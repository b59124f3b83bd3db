"""``release_freed_heap``: precompute hands the heap's freed pages back to the OS between frames."""

from __future__ import annotations

import ctypes.util
import sys

import pytest

from mvsa_splat.precompute.estimator import release_freed_heap


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024


@pytest.mark.skipif(not sys.platform.startswith("linux") or "musl" in (ctypes.util.find_library("c") or ""),
                    reason="glibc's malloc_trim")
def test_release_freed_heap_returns_freed_blocks():
    # 200 MB of 4 kB blocks (malloc'd: above pymalloc's 512 B), all freed but the last, which pins
    # the top of the heap: glibc keeps the freed pages mapped until they are trimmed
    blocks = [bytearray(4000) for _ in range(50_000)]
    last = blocks[-1]
    del blocks[:-1]
    before = _rss_mb()
    assert release_freed_heap() is True
    after = _rss_mb()
    assert before - after > 100, f"RSS {before:.0f} -> {after:.0f} MB"
    assert len(last) == 4000

