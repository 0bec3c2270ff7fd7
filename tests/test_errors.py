"""The one error boundary (``unim2ae.cli.main`` + ``unim2ae.errors``): every family has its own exit code and a
one-line message naming the file; tracebacks only with ``--debug``; a bug is ``internal`` with a hint."""

from __future__ import annotations

import errno

import pytest

import unim2ae.commands.export as export_cmd
from unim2ae import errors
from unim2ae.cli import main
from unim2ae.config import ConfigError
from unim2ae.data.errors import DataError
from unim2ae.train.checkpoint import CheckpointError
from unim2ae.train.distributed import PeerLostError
from unim2ae.train.export import ExportError
from unim2ae.train.loop import NonFiniteLossError

FAMILY_OF = [
    (ConfigError("train.lr: bad"), errors.EXIT_USAGE),
    (DataError("/d/v1.0-mini/ego_pose.json", "row abc: translation is NaN"), errors.EXIT_DATA),
    (CheckpointError("/r/step_1/model.safetensors: damaged"), errors.EXIT_CHECKPOINT),
    (ExportError("/x.safetensors: not a unim2ae export"), errors.EXIT_CHECKPOINT),
    (NonFiniteLossError("no finite step"), errors.EXIT_NONFINITE),
    (PeerLostError("rank 0: an all-reduce failed"), errors.EXIT_DISTRIBUTED),
    (PermissionError(errno.EACCES, "Permission denied", "/d/samples/x.bin"), errors.EXIT_FILESYSTEM),
    (IsADirectoryError(errno.EISDIR, "Is a directory", "/out"), errors.EXIT_FILESYSTEM),
    (OSError(errno.ENOSPC, "No space left on device"), errors.EXIT_FILESYSTEM),
    (KeyboardInterrupt(), errors.EXIT_INTERRUPTED),
    (KeyError("filename"), errors.EXIT_INTERNAL),
    (ZeroDivisionError("division by zero"), errors.EXIT_INTERNAL),
]


def test_every_family_has_its_own_code():
    codes = [errors.EXIT_OK, errors.EXIT_FAILED, errors.EXIT_USAGE, errors.EXIT_DATA, errors.EXIT_CHECKPOINT,
             errors.EXIT_NONFINITE, errors.EXIT_FILESYSTEM, errors.EXIT_DISTRIBUTED, errors.EXIT_INTERNAL,
             errors.EXIT_INTERRUPTED]
    assert len(set(codes)) == len(codes)
    for exc, code in FAMILY_OF:
        assert errors.classify(exc)[0] == code, exc


@pytest.mark.parametrize(("exc", "code"), FAMILY_OF)
def test_the_boundary_prints_one_line_and_returns_the_code(monkeypatch, capsys, exc, code):
    def fail(args):
        raise exc

    monkeypatch.setattr(export_cmd, "run", fail)
    assert main(["export", "--checkpoint", "c", "--out", "o"]) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and err.startswith("unim2ae export: ")
    if isinstance(exc, OSError) and exc.filename:
        assert exc.filename in err  # the file is named
    if code == errors.EXIT_INTERNAL:
        assert "internal error" in err and "--debug" in err and type(exc).__name__ in err


def test_debug_adds_the_traceback_and_keeps_the_code(monkeypatch, capsys):
    def fail(args):
        raise KeyError("filename")

    monkeypatch.setattr(export_cmd, "run", fail)
    for argv in (["--debug", "export"], ["export", "--debug"]):  # before or after the command
        assert main([*argv, "--checkpoint", "c", "--out", "o"]) == errors.EXIT_INTERNAL
        err = capsys.readouterr().err
        assert "Traceback" in err and "in fail" in err and "rerun with --debug" not in err
