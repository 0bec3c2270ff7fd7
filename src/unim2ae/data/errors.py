"""The one exception type for bad input data. Its message names the file and the problem."""

from __future__ import annotations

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
