"""The exception types for bad input data. Every message names the file and the problem.

:class:`DataError` is the one type callers catch. :class:`TableError` is the DataError of a table
folder that fails validation: it carries every :class:`TableProblem` found (table file, row token,
field), so a caller can list them all instead of the first one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class DataError(ValueError):
    """Bad or missing input data (a sensor file, a table folder, a calibration).

    Args:
        path: the file or folder at fault (``None`` when no single file is to blame).
        problem: what is wrong, in words.
    """

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


@dataclass(frozen=True)
class TableProblem:
    """One thing wrong with one nuScenes table.

    Attributes:
        path: the table file (``<version folder>/<table>.json``).
        table: the table name (``ego_pose``).
        token: the row's token, ``#<i>`` for a row without a usable token, ``None`` for the whole table.
        field: the field at fault, ``None`` when no single field is.
        message: what is wrong, in words.
    """

    path: str
    table: str
    token: str | None
    field: str | None
    message: str

    def describe(self) -> str:
        """The problem without the file: ``<table> <token> field '<field>': <message>``."""
        where = self.table if self.token is None else f"{self.table} {self.token}"
        if self.field is not None:
            where = f"{where} field '{self.field}'"
        return f"{where}: {self.message}"

    def __str__(self) -> str:
        return f"{self.path}: {self.describe()}"


# how many problems the message of a TableError spells out (all of them stay in ``problems``)
MESSAGE_PROBLEMS = 5


class TableError(DataError):
    """The tables of a version folder are unsound; ``problems`` lists every problem found.

    ``path`` is the table file of the first problem (the version folder when they span several files).
    """

    def __init__(self, version_dir: str | Path, problems: list[TableProblem] | tuple[TableProblem, ...]) -> None:
        self.problems = tuple(problems)
        if not self.problems:
            raise ValueError("a TableError needs at least one problem")
        files = {p.path for p in self.problems}
        path = self.problems[0].path if len(files) == 1 else str(version_dir)
        shown = "; ".join(p.describe() if len(files) == 1 else str(p) for p in self.problems[:MESSAGE_PROBLEMS])
        more = len(self.problems) - MESSAGE_PROBLEMS
        tail = f"; and {more} more" if more > 0 else ""
        super().__init__(
            path,
            f"{len(self.problems)} problem(s) in the tables (`unim2ae check-data` lists them all): {shown}{tail}",
        )
