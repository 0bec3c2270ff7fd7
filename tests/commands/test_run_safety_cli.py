"""Runs never lose work, through the CLI: a non-empty ``--out`` is refused (``--overwrite`` replaces the run
files), zero or negative lengths are errors, and a damaged checkpoint is a CheckpointError (exit 4) naming the file
for export, evaluate and visualize, never a result. Everything here is refused before any training step."""

from __future__ import annotations

import pytest

from unim2ae.cli import main
from unim2ae.errors import EXIT_CHECKPOINT, EXIT_USAGE
from unim2ae.train import run_config as rc
from unim2ae.train.checkpoint import save_checkpoint, state_dict_for_saving
from unim2ae.train.run_dir import RUN_FILES, check_out, clear_run_files


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A run directory with one checkpoint of the (untrained) tiny UniM2AE."""
    run = tmp_path_factory.mktemp("safety") / "run"
    cfg = rc.run_preset("tiny")
    text = rc.dumps(cfg)
    save_checkpoint(run / "checkpoints", 1, state_dict_for_saving(rc.build_model(cfg)), {"format": 1}, text, 2)
    (run / "config.yaml").write_text(text)
    return run


def _pretrain(data, out, *extra):
    return main(["pretrain", "--data", str(data), "--preset", "tiny", "--out", str(out), *extra])


def test_out_must_be_empty_a_directory_and_resumable(tmp_path, capsys):
    data = tmp_path / "no-data"  # never opened: --out is checked first
    as_file = tmp_path / "file"
    as_file.write_text("x")
    assert _pretrain(data, as_file) == EXIT_USAGE
    assert "is a file" in capsys.readouterr().err

    stale = tmp_path / "stale"  # a previous run's config and metrics, no checkpoint
    stale.mkdir()
    (stale / "config.yaml").write_text("old: config\n")
    (stale / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    assert _pretrain(data, stale, "--steps", "2") == EXIT_USAGE
    err = capsys.readouterr().err
    assert "cannot be resumed" in err and "--overwrite" in err and "config.yaml" in err
    assert (stale / "config.yaml").read_text() == "old: config\n"  # untouched, not appended to
    assert (stale / "metrics.jsonl").read_text() == '{"step": 1, "loss": 1.0}\n'


def test_overwrite_clears_only_the_run_files(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints" / "step_00000001").mkdir(parents=True)
    for name in ("config.yaml", "metrics.jsonl", "notes.txt"):
        (run / name).write_text("x")
    with pytest.raises(Exception, match="already holds a run; continue it with --resume"):
        check_out(run)
    assert check_out(run, overwrite=True) == run
    assert sorted(clear_run_files(run)) == sorted(n for n in RUN_FILES if n in ("config.yaml", "metrics.jsonl",
                                                                                 "checkpoints"))
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("length", [["--steps", "0"], ["--steps", "-3"], ["--epochs", "0"], ["--epochs", "-1"]])
def test_zero_or_negative_lengths_are_errors(tiny_run, capsys, length):
    assert main(["pretrain", "--resume", str(tiny_run), *length]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert f"{length[0]} must be >= 1, got {length[1]}" in err


def test_export_out_that_is_a_directory_is_refused_and_leaves_nothing(tiny_run, tmp_path, capsys):
    out = tmp_path / "dir"
    out.mkdir()
    assert main(["export", "--checkpoint", str(tiny_run), "--out", str(out)]) == EXIT_USAGE
    assert "is a directory" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [out] and not list(out.iterdir())  # no temp file left behind
    good = tmp_path / "enc.safetensors"
    assert main(["export", "--checkpoint", str(tiny_run), "--out", str(good)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "enc.json", "enc.safetensors"]


@pytest.mark.parametrize("where", [16, -1])  # inside the safetensors header, the last byte of the tensor data
def test_a_damaged_checkpoint_is_refused_by_export_and_evaluate(tiny_run, tmp_path, capsys, where):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    weights = run / "checkpoints" / "step_00000001" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[where] ^= 0x20
    weights.write_bytes(bytes(data))
    out = tmp_path / "enc.safetensors"
    assert main(["export", "--checkpoint", str(run), "--out", str(out)]) == EXIT_CHECKPOINT
    err = capsys.readouterr().err
    assert f"{weights}: damaged (sha256" in err and not out.exists()
    assert main(["evaluate", "--checkpoint", str(run), "--data", str(tmp_path), "--split", "mini_val",
                 "--out", str(tmp_path / "eval")]) == EXIT_CHECKPOINT
    assert f"{weights}: damaged" in capsys.readouterr().err
    assert main(["visualize", "--checkpoint", str(run), "--out", str(tmp_path / "viz")]) == EXIT_CHECKPOINT
    assert f"{weights}: damaged" in capsys.readouterr().err


def test_visualize_reports_a_bad_dataroot_through_the_error_boundary(tiny_run, tmp_path, capsys):
    """A data problem is the data family (exit 3) on stderr naming the dataroot, not a local exit 2 on stdout."""
    from unim2ae.errors import EXIT_DATA

    missing = tmp_path / "no_such_dataroot"
    assert main(["visualize", "--checkpoint", str(tiny_run), "--data", str(missing),
                 "--out", str(tmp_path / "viz")]) == EXIT_DATA
    captured = capsys.readouterr()
    assert "error (data)" in captured.err and str(missing) in captured.err and "error" not in captured.out
