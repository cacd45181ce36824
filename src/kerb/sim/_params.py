"""Packed parameter vectors: a config dataclass laid out as the float64 vector numba kernels read.

A :class:`ParamLayout` numbers the columns from the dataclass's fields, in field order: one
column per scalar field (int, float and bool, stored as float), a block of ``blocks[name]``
columns per tuple field (its values first, zeros after), nothing for the fields in ``skip``;
then one column per name in ``derived``, for values computed from the fields (a unit
conversion, a product, coefficients), which :meth:`ParamLayout.pack` takes as keywords. A
module reads its ``P_*`` constants from its layout, so no column index is written by hand:
adding, removing or reordering a field renumbers every column consistently. Numba reads the
constants as compile-time integers, as it would literals.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np


class ParamLayout:
    """The column layout of the packed parameter vector of a config dataclass."""

    def __init__(
        self,
        config_cls: type,
        *,
        skip: Iterable[str] = (),
        blocks: Mapping[str, int] | None = None,
        derived: Iterable[str] = (),
    ) -> None:
        self.config_cls = config_cls
        names = [f.name for f in dataclasses.fields(config_cls)]
        skip = tuple(skip)
        blocks = dict(blocks or {})
        derived = tuple(derived)
        for name in (*skip, *blocks):
            if name not in names:
                raise ValueError(f"{config_cls.__name__} has no field {name!r}")
        if set(skip) & set(blocks):
            raise ValueError(f"fields both skipped and blocked: {sorted(set(skip) & set(blocks))}")
        if set(derived) & set(names):
            raise ValueError(
                f"derived columns named like fields: {sorted(set(derived) & set(names))}"
            )
        if any(size < 1 for size in blocks.values()):
            raise ValueError(f"block sizes must be >= 1, got {blocks}")
        self.fields: tuple[str, ...] = tuple(n for n in names if n not in skip)
        """The packed fields, in column order."""
        self.blocks: dict[str, int] = blocks
        """Tuple fields and their number of columns."""
        self.derived: tuple[str, ...] = derived
        """The derived columns, after the fields."""
        self.columns: dict[str, int] = {}
        """First column of each packed field and derived value."""
        col = 0
        for name in (*self.fields, *derived):
            self.columns[name] = col
            col += blocks.get(name, 1)
        self.size: int = col
        """Length of the vector."""

    def __getitem__(self, name: str) -> int:
        """First column of field or derived value ``name``."""
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(
                f"{self.config_cls.__name__} packs no {name!r}; columns: {', '.join(self.columns)}"
            ) from None

    def pack(self, config: Any, **derived: float) -> np.ndarray:
        """The float64 vector (:attr:`size`,) of ``config``, with the ``derived`` values given
        by keyword (each one of :attr:`derived`, all of them)."""
        if set(derived) != set(self.derived):
            raise ValueError(
                f"pack needs exactly the derived values {sorted(self.derived)}, got "
                f"{sorted(derived)}"
            )
        p = np.zeros(self.size, dtype=np.float64)
        for name in self.fields:
            value = getattr(config, name)
            col = self.columns[name]
            if name in self.blocks:
                values = tuple(value)
                if len(values) > self.blocks[name]:
                    raise ValueError(
                        f"{name} has {len(values)} values, its block {self.blocks[name]} columns"
                    )
                p[col : col + len(values)] = values
            elif isinstance(value, numbers.Real):
                p[col] = float(value)
            else:
                raise TypeError(
                    f"{self.config_cls.__name__}.{name} is {type(value).__name__}: a packed field "
                    f"must be a number (or a tuple given a block, or skipped)"
                )
        for name, value in derived.items():
            p[self.columns[name]] = float(value)
        return p
