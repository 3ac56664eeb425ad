"""The base period of a changing task set: a multiset's gcd, kept in O(log n)."""

from __future__ import annotations

import math
from collections.abc import Iterable

__all__ = ["GcdSet"]


class GcdSet:
    """A multiset of positive ints and its gcd, kept in O(log n) per change.

    The distinct values are the leaves of a binary tree whose inner nodes hold
    the gcd of their children, so removing a value (which may coarsen the gcd)
    never rescans the others. The tree shrinks again when most leaves are free.
    """

    __slots__ = ("_count", "_free", "_leaf", "_size", "_tree")

    def __init__(self, values: Iterable[int] = ()) -> None:
        self._count: dict[int, int] = {}
        self._leaf: dict[int, int] = {}
        self._size = 1
        self._tree = [0, 0]
        self._free = [0]
        for value in values:
            self.add(value)

    def __len__(self) -> int:
        return sum(self._count.values())

    @property
    def gcd(self) -> int:
        """The gcd of every value (0 when empty)."""
        return self._tree[1] if self._size > 1 else self._tree[self._size]

    def gcd_with(self, *values: int) -> int:
        """The gcd if ``values`` were added too."""
        return math.gcd(self.gcd, *values)

    def add(self, value: int) -> None:
        count = self._count.get(value, 0)
        self._count[value] = count + 1
        if count:
            return
        if not self._free:
            self._resize(self._size * 2)
        leaf = self._free.pop()
        self._leaf[value] = leaf
        self._set(leaf, value)

    def remove(self, value: int) -> None:
        count = self._count[value] - 1
        if count:
            self._count[value] = count
            return
        del self._count[value]
        leaf = self._leaf.pop(value)
        self._set(leaf, 0)
        self._free.append(leaf)
        if self._size > 8 and len(self._leaf) < self._size // 4:
            self._resize(self._size // 2)

    def shrink(self) -> None:
        """Copy the tables (see ``GridTimer.shrink``)."""
        self._count, self._leaf = dict(self._count), dict(self._leaf)

    def _set(self, leaf: int, value: int) -> None:
        tree = self._tree
        i = leaf + self._size
        tree[i] = value
        i >>= 1
        gcd = math.gcd
        while i:
            tree[i] = gcd(tree[2 * i], tree[2 * i + 1])
            i >>= 1

    def _resize(self, size: int) -> None:
        values = list(self._leaf)
        tree = [0] * (2 * size)
        self._leaf = {}
        for leaf, value in enumerate(values):
            tree[size + leaf] = value
            self._leaf[value] = leaf
        for i in range(size - 1, 0, -1):
            tree[i] = math.gcd(tree[2 * i], tree[2 * i + 1])
        self._size, self._tree = size, tree
        self._free = list(range(size - 1, len(values) - 1, -1))
