"""Named records: a block's parameters and state as numpy structured arrays, built by keyword.

A :class:`Record` is a field list (each field a name with its unit in it, and a description). Its
values live in a structured array with one row per instance (one per EMA, or a single row for a
rig-wide block); the compiled kernels read and write them by name (``p[i].lvdt_gain``), which numba
compiles to the same fixed-offset loads as an indexed flat array. So no value is ever bound by
position: :meth:`Record.pack` refuses a missing or an extra field, naming it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


class Record:
    """A named field list of one block. ``fields``: name -> description (unit in the name or here).

    Fields are float64 unless listed in ``integers`` (ids into MuJoCo's arrays, switches, counters).
    """

    def __init__(self, name: str, fields: Mapping[str, str], integers: Iterable[str] = ()):
        self.name = name
        self.fields = dict(fields)
        ints = set(integers)
        unknown = ints - set(self.fields)
        if unknown:
            raise ValueError(f"record {name}: integer fields {sorted(unknown)} are not fields")
        self.dtype = np.dtype([(f, np.int64 if f in ints else np.float64) for f in self.fields])

    def __repr__(self) -> str:
        return f"Record({self.name!r}, {list(self.fields)})"

    def _check(self, values: Mapping) -> None:
        missing = [f for f in self.fields if f not in values]
        extra = [k for k in values if k not in self.fields]
        if missing or extra:
            parts = ([f"missing {missing}"] if missing else []) + ([f"unknown {extra}"] if extra else [])
            raise TypeError(f"record {self.name}: " + ", ".join(parts))

    def pack(self, **values) -> np.recarray:
        """One row (an array of shape (1,)) from every field by keyword."""
        return self.pack_rows([values])

    def pack_rows(self, rows: Iterable[Mapping]) -> np.recarray:
        """One row per mapping (e.g. one per EMA), each with every field."""
        rows = list(rows)
        out = self.zeros(len(rows))
        for k, row in enumerate(rows):
            self._check(row)
            for f, v in row.items():
                out[f][k] = v
        return out

    def zeros(self, *shape: int) -> np.recarray:
        """Rows of zeros (default one): the initial state. A recarray, so that a row's fields are
        attributes in Python too (``NUMBA_DISABLE_JIT=1`` runs the kernels on the same arrays)."""
        return np.zeros(shape or (1,), self.dtype).view(np.recarray)

    def describe(self) -> list[tuple[str, str]]:
        return list(self.fields.items())


def as_dict(row) -> dict:
    """A record row as a plain dict (for tests, reports and debugging)."""
    return {f: row[f].item() for f in row.dtype.names}
