"""The one exception type for bad input.

Every problem with data a user gave us (a CSV, a rig file, a recording, a CLI argument) raises `InputError`,
naming the file, the row or key, and what is wrong. The CLI turns it into one line on stderr and exit status 2.
Programming errors stay ordinary exceptions.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input. `source` is the file (or other origin), `where` the row/key/field, `problem` what is wrong.

    str(err) reads "track.csv: row 7: column 'lat' is NaN".
    """

    def __init__(self, problem: str, source: str | None = None, where: str | None = None):
        self.problem = problem
        self.source = None if source is None else str(source)
        self.where = where
        super().__init__(self.__str__())

    def __str__(self) -> str:
        parts = [p for p in (self.source, self.where, self.problem) if p]
        return ": ".join(parts)
