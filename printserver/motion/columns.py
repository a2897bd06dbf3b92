"""Sequences kept as columns of numbers, an item made only when one is asked for: a big job's plan
has hundreds of thousands of zones, stretches and segments, and what steps it meets them one at a
time (a plan that crosses processes is unpickled in a tenth of a second, not seconds)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar, overload

import numpy as np

T = TypeVar("T")


class Columns(Sequence[T]):
    """A sequence whose `_make(k)` builds item k (0 <= k < len) from the columns it keeps."""

    __slots__ = ()

    def _make(self, k: int) -> T:
        raise NotImplementedError

    @overload
    def __getitem__(self, k: int) -> T: ...

    @overload
    def __getitem__(self, k: slice) -> list[T]: ...

    def __getitem__(self, k: int | slice) -> T | list[T]:
        if isinstance(k, slice):
            return [self._make(i) for i in range(*k.indices(len(self)))]
        return self._make(range(len(self))[k])  # IndexError, negative indices: as a list's

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and len(self) == len(other) and all(a == b for a, b in zip(self, other))

    __hash__ = None  # type: ignore[assignment]


class Floats(Columns[float]):
    """Numbers kept as one array (a big job's junctions, its feeds per move): each read as a float
    when asked for, the array itself to numpy."""

    __slots__ = ("values",)

    def __init__(self, values: np.ndarray) -> None:
        self.values = values

    def __len__(self) -> int:
        return len(self.values)

    def _make(self, k: int) -> float:
        return self.values.item(k)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        return self.values if dtype is None else self.values.astype(dtype)
