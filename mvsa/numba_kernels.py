"""Loading the numba kernels of ``mvsa`` once, with the PyTorch paths as the fallback."""

from __future__ import annotations

import functools
from typing import Callable, TypeVar

T = TypeVar("T")


def compiled_or_none(warm_up: Callable[[], T]) -> Callable[[], T | None]:
    """``warm_up`` imports kernels and calls them once on tiny inputs (so that they compile, or numba loads its
    cache, here rather than in the first real call), and returns them. The wrapper returns that, or None where
    numba is missing, has no LLVM target for this CPU or the compile fails (the caller's PyTorch path), computed
    on the first call only."""

    @functools.cache
    def load() -> T | None:
        try:
            return warm_up()
        except Exception:
            return None

    functools.update_wrapper(load, warm_up)
    return load
