"""A memory-bounded LRU of per-frame tensors (resized images, matching features, mono features).

Each frame of a capture is a source for several neighbouring reference frames; with the cache its
image is read and its matching features are computed once, not once per use. The bound is in bytes
(tensor storage), so a long capture streams through a fixed amount of memory.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Hashable

import torch


def tensor_bytes(value) -> int:
    """Storage of a tensor or a (nested) tuple/list/dict of tensors."""
    if isinstance(value, torch.Tensor):
        return value.numel() * value.element_size()
    if isinstance(value, (list, tuple)):
        return sum(tensor_bytes(v) for v in value)
    if isinstance(value, dict):
        return sum(tensor_bytes(v) for v in value.values())
    return 0


class FeatureCache:
    """LRU keyed by anything hashable, e.g. ``("matching", frame_index)``.

    ``max_bytes = 0`` disables caching (every ``get_or_compute`` computes), which the benchmark
    uses to measure what the cache buys.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[Hashable, tuple[object, int]] = OrderedDict()
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items

    def get(self, key: Hashable):
        item = self._items.get(key)
        if item is None:
            return None
        self._items.move_to_end(key)
        return item[0]

    def put(self, key: Hashable, value) -> None:
        size = tensor_bytes(value)
        if key in self._items:
            self.bytes -= self._items.pop(key)[1]
        if size > self.max_bytes:
            return  # larger than the whole cache: do not flush everything for it
        self._items[key] = (value, size)
        self.bytes += size
        while self.bytes > self.max_bytes:
            _, (_, old_size) = self._items.popitem(last=False)
            self.bytes -= old_size
            self.evictions += 1

    def discard(self, key: Hashable) -> None:
        """Forget ``key`` (a frame no later step uses): its memory is freed now, not when the bound is hit."""
        item = self._items.pop(key, None)
        if item is not None:
            self.bytes -= item[1]

    def get_or_compute(self, key: Hashable, compute: Callable[[], object]):
        value = self.get(key)
        if value is not None:
            self.hits += 1
            return value
        self.misses += 1
        value = compute()
        self.put(key, value)
        return value

    def stats(self) -> dict[str, int]:
        return {
            "hits": self.hits,
            "misses": self.misses,
            "evictions": self.evictions,
            "entries": len(self._items),
            "bytes": self.bytes,
            "max_bytes": self.max_bytes,
        }
