"""A CSV log that a resumed run can cut back to its last checkpoint; written atomically."""
from __future__ import annotations

import csv
import os

from cac_jax.io import atomic_open


class CsvLog:
    """CSV log whose header is fixed by its first row; rows beyond a step can be dropped (on resume,
    anything written after the last checkpoint is discarded and redone). Every change rewrites the
    whole file atomically, so a kill mid-write leaves the previous version, never a torn last row."""

    def __init__(self, path):
        self.path = path

    def _read(self):
        if not os.path.exists(self.path):
            return None, []
        with open(self.path, newline="") as f:
            reader = csv.DictReader(f)
            return reader.fieldnames, list(reader)

    def rows(self) -> list[dict]:
        """Every row as a dict of strings ([] before the first write)."""
        return self._read()[1]

    def steps(self) -> set[int]:
        return {int(r["step"]) for r in self._read()[1]}

    def truncate_after(self, step):
        fields, rows = self._read()
        if fields is None:
            return
        keep = [r for r in rows if int(r["step"]) <= step]
        if not keep:
            os.remove(self.path)
            return
        self._rewrite(fields, keep)

    def append(self, rows):
        if not rows:
            return
        fields, old = self._read()
        self._rewrite(fields or list(rows[0].keys()), old + list(rows))

    def _rewrite(self, fields, rows):
        with atomic_open(self.path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
