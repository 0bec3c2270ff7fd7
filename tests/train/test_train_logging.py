"""metrics.jsonl: torn last line tolerated, resume truncation, non-finite values stay readable."""

from __future__ import annotations

import json

import pytest

from unim2ae.train.logging import RunLogger, read_metrics


def _rec(step, loss=1.0):
    return {"step": step, "loss": loss, "lr": 1e-3, "samples_per_s": 2.0}


def test_resume_drops_records_after_the_checkpoint(tmp_path):
    log = RunLogger(tmp_path, total_steps=10, progress=False)
    for s in range(1, 6):
        log.log_step(_rec(s), write=True)
    log.event("skipped_step", step=5)
    log.log_step(_rec(6, float("nan")), write=True)
    log.close()
    recs = read_metrics(tmp_path)
    assert recs[-1]["loss"] == "nan" and all("eta_s" in r for r in recs if "loss" in r)
    log = RunLogger(tmp_path, total_steps=10, start_step=3, progress=False)
    log.log_step(_rec(4, 2.0), write=True)
    log.close()
    assert [(r["step"], r["loss"]) for r in read_metrics(tmp_path)] == [(1, 1.0), (2, 1.0), (3, 1.0), (4, 2.0)]


def test_torn_last_line_is_ignored_but_a_torn_middle_is_an_error(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text(json.dumps(_rec(1)) + "\n" + '{"step": 2, "lo')
    assert [r["step"] for r in read_metrics(f)] == [1]
    f.write_text('{"st\n' + json.dumps(_rec(1)) + "\n")
    with pytest.raises(ValueError, match="metrics.jsonl:1"):
        read_metrics(f)


def test_other_ranks_write_nothing(tmp_path):
    log = RunLogger(tmp_path / "r1", total_steps=3, enabled=False)
    log.log_step(_rec(1), write=True)
    log.close()
    assert not (tmp_path / "r1").exists()


def test_tensorboard_events_when_importable(tmp_path, monkeypatch):
    import sys
    import types

    calls = []

    class FakeWriter:  # stands in for torch.utils.tensorboard.SummaryWriter (tensorboard is optional)
        def __init__(self, log_dir, purge_step):
            calls.append(("init", log_dir, purge_step))

        def add_scalar(self, tag, value, step):
            calls.append((tag, value, step))

        def close(self):
            calls.append(("close",))

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=FakeWriter))
    log = RunLogger(tmp_path, total_steps=5, start_step=2, progress=False)
    log.log_step(_rec(3, 0.5), write=True)
    log.close()
    assert calls[0] == ("init", str(tmp_path / "tb"), 3)
    assert ("train/loss", 0.5, 3) in calls and calls[-1] == ("close",)


def test_real_tensorboard_event_files(tmp_path):
    """With the `log` extra installed (as `make test` does), real event files hold the logged scalars."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = RunLogger(tmp_path, total_steps=5, progress=False)
    for s, loss in [(1, 3.0), (2, 2.0), (3, 1.5)]:
        log.log_step(_rec(s, loss), write=True)
    log.close()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert "train/loss" in acc.Tags()["scalars"]
    assert [(e.step, e.value) for e in acc.Scalars("train/loss")] == [(1, 3.0), (2, 2.0), (3, 1.5)]


def test_progress_bar_shows_loss_lr_samples_per_s_and_eta(tmp_path, capsys):
    log = RunLogger(tmp_path, total_steps=8, start_step=2, progress=True)
    for s in range(3, 6):
        log.log_step({**_rec(s, loss=0.5), "samples_per_s": 3.25}, write=False)
    log.close()
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert "5/8" in bar, bar
    assert "loss=0.5000" in bar and "lr=1.00e-03" in bar and "samples/s=3.2" in bar, bar
    elapsed, remaining = bar.split("[", 1)[1].split(",")[0].split("<")  # tqdm's [elapsed<ETA, rate]
    assert remaining.strip() not in ("", "?"), bar
