"""The process-memory helpers: the peak RSS follows an allocation, freed heap goes back."""
from __future__ import annotations

import numpy as np

from kls_fusion.pipeline.memory import peak_rss_mb, release_freed_memory, rss_mb


def test_peak_follows_an_allocation_and_the_freed_heap_is_released() -> None:
    before = peak_rss_mb()
    blocks = [np.ones(8000) for _ in range(6_250)]  # 400 MB in 64 kB blocks: the heap, not mmap
    during = rss_mb()
    assert during > 300 and peak_rss_mb() >= max(before, 0.99 * during)  # the high-water mark lags a little
    del blocks
    released = release_freed_memory()
    after = rss_mb()
    assert isinstance(released, bool)
    if released:  # glibc: the free pages are back with the system
        assert after < during - 250
    assert peak_rss_mb() >= 0.99 * during
