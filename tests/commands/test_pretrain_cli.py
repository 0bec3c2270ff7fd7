"""``unim2ae pretrain / visualize / export`` end to end on the tiny preset and a tiny synthetic dataroot."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch
from PIL import Image

from unim2ae.cli import main
from unim2ae.train import run_config as rc
from unim2ae.train.checkpoint import list_checkpoints, load_checkpoint
from unim2ae.train.export import load_into, load_part, read_manifest
from unim2ae.train.logging import read_metrics


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo") / "data"
    assert main(["make-demo-data", str(root), "--scenes", "1", "--samples-per-scene", "2", "--seed", "0",
                 "--image-size", "352", "198", "--azimuth-steps", "256", "--quiet"]) == 0
    return root


def _losses(run):
    return {r["step"]: r["loss"] for r in read_metrics(run) if "loss" in r}


@pytest.mark.slow
def test_pretrain_resume_visualize_export(demo_root, tmp_path):
    run = tmp_path / "run"
    args = ["pretrain", "--data", str(demo_root), "--preset", "tiny", "--out", str(run), "--steps", "2",
            "--batch-size", "1", "--train.ckpt_interval=1", "--train.progress", "false"]
    assert main(args) == 0
    cfg = rc.load(run / "config.yaml")
    assert cfg.preset == "tiny" and cfg.train.steps == 2 and cfg.train.batch_size == 1 and not cfg.train.progress
    assert cfg.data.resize_lim[0] > rc.data_preset("tiny").resize_lim[0]  # adapted to the 352-px-wide images
    assert [p.name for p in list_checkpoints(run / "checkpoints")] == ["step_00000001", "step_00000002"]
    recs = [r for r in read_metrics(run) if "loss" in r]
    assert [r["step"] for r in recs] == [1, 2] and all(math.isfinite(r["loss"]) for r in recs)
    assert {"terms/lidar_occupancy", "terms/lidar_chamfer_src", "terms/camera_pixel"} <= set(recs[0])
    assert load_checkpoint(run).config_yaml == (run / "config.yaml").read_text()

    # a new run into the same directory is refused; --resume continues it
    assert main(args) == 2

    # resume exactness with the real model: drop the last checkpoint, resume, get the same step 2
    again = tmp_path / "again"
    shutil.copytree(run, again)
    shutil.rmtree(again / "checkpoints" / "step_00000002")
    assert main(["pretrain", "--resume", str(again)]) == 0
    assert _losses(again) == _losses(run)  # bit-exact: masks, data order, augmentation, BN statistics
    a, b = load_checkpoint(run), load_checkpoint(again)
    assert b.step == 2 and all(torch.equal(a.weights[k], b.weights[k]) for k in a.weights)

    # pictures
    viz = tmp_path / "viz"
    assert main(["visualize", "--checkpoint", str(run), "--out", str(viz)]) == 0
    for name in ("cam_0.png", "lidar_bev_0.png", "loss_curve.png"):
        w, h = Image.open(viz / name).size
        assert w >= 800 and h >= 500, name

    # export → fresh modules, no missing keys
    out = tmp_path / "encoders.safetensors"
    assert main(["export", "--checkpoint", str(run), "--out", str(out)]) == 0
    manifest = read_manifest(out)
    assert set(manifest["parts"]) == {"lidar_vfe", "lidar_sst_encoder", "camera_swin", "lidar_to_volume",
                                      "camera_to_volume", "mmim"}
    assert json.loads(out.with_suffix(".json").read_text())["info"]["step"] == 2
    fresh = rc.build_model(rc.loads(json.dumps(manifest["config"])))
    load_into(fresh, out)
    for name, part in manifest["parts"].items():
        module = fresh.get_submodule(part["module"])
        for k, v in module.state_dict().items():
            assert torch.equal(v, a.weights[f"{part['module']}.{k}"]), (name, k)
    swin = rc.build_model(cfg).camera  # a standalone freshly built MaskedSwin
    load_part(swin, out, "camera_swin")


def test_bad_override_and_missing_resume_are_clear_errors(demo_root, tmp_path, capsys):
    base = ["pretrain", "--data", str(demo_root), "--preset", "tiny", "--out", str(tmp_path / "r")]
    assert main(base + ["--train.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err
    assert main(base + ["--train.lr=fast"]) == 2
    assert "train.lr" in capsys.readouterr().err
    assert main(base + ["--model.lidar.d_model=64"]) == 2  # values that contradict: a config error, not internal
    err = capsys.readouterr().err
    assert "model.lidar.d_model" in err and "vfe channel" in err and "internal" not in err
    assert main(["pretrain", "--resume", str(tmp_path / "nothing")]) == 2


@pytest.mark.slow
def test_cli_run_killed_inside_a_checkpoint_write_resumes_exactly(demo_root, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    def args(out):
        return ["pretrain", "--data", str(demo_root), "--preset", "tiny", "--out", str(out), "--steps", "3",
                "--batch-size", "1", "--train.ckpt_interval=1", "--train.progress=false"]

    run, marker = tmp_path / "killed", tmp_path / "paused"
    env = {**os.environ, "UNIM2AE_TEST_PAUSE": "checkpoint@2", "UNIM2AE_TEST_PAUSE_MARKER": str(marker),
           "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "unim2ae", *args(run)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert proc.poll() is None, "the run ended before the pause"
        assert time.monotonic() < deadline, "the run never reached the pause"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert [p.name for p in list_checkpoints(run / "checkpoints")] == ["step_00000001"]
    # resume and the reference run as fresh processes too, like the killed one: this pytest process imported the
    # code when the session began, and in a checkout others edit meanwhile its config dataclasses can lack a key
    # the subprocess wrote (the resume then fails with a ConfigError, exit 2), or its kernels can differ
    for argv in (["pretrain", "--resume", str(run)], args(tmp_path / "straight")):
        done = subprocess.run([sys.executable, "-m", "unim2ae", *argv], env={**os.environ, "OMP_NUM_THREADS": "1"},
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
    assert _losses(run) == _losses(tmp_path / "straight") and sorted(_losses(run)) == [1, 2, 3]


def test_an_unknown_preset_is_refused_by_the_cli_and_on_resume(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # argparse: the choices are unim2ae.config.PRESETS
        main(["pretrain", "--data", str(tmp_path), "--preset", "huge", "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "'huge'" in err and "'paper'" in err and "'tiny'" in err
    run = tmp_path / "edited"
    run.mkdir()
    (run / "config.yaml").write_text(rc.dumps(rc.run_preset("tiny")).replace("preset: tiny", "preset: huge"))
    assert main(["pretrain", "--resume", str(run)]) == 2
    assert "unknown run preset 'huge'; known: paper, tiny" in capsys.readouterr().err


@pytest.mark.slow
def test_pretrain_trains_under_cpu_bf16_autocast(demo_root, tmp_path):
    """``--train.amp=bf16`` trains on the CPU: the amp is recorded, every loss is finite, and each step's loss tracks
    the fp32 run's (same data, same masks) within 2 %. (fp16 with a CPU GradScaler is covered at the model level in
    tests/models/test_unim2ae_autocast.py, so the suite runs one CLI pass less.)"""
    def run(amp):
        out = tmp_path / amp
        assert main(["pretrain", "--data", str(demo_root), "--preset", "tiny", "--out", str(out), "--steps", "3",
                     "--batch-size", "1", f"--train.amp={amp}", "--train.lr=2e-3", "--train.warmup_steps=0",
                     "--train.ckpt_interval=3", "--train.progress=false"]) == 0
        start = next(r for r in read_metrics(out) if r.get("event") == "start")
        return start, _losses(out)

    start32, fp32 = run("auto")  # auto = fp32 on the CPU (`--train.amp=off` parses as YAML false: refused)
    assert start32["amp"] == "fp32"
    for amp in ("bf16",):
        start, losses = run(amp)
        assert start["amp"] == amp and start["device"] == "cpu"
        assert sorted(losses) == [1, 2, 3] and all(math.isfinite(v) for v in losses.values())
        for step, value in losses.items():
            assert value == pytest.approx(fp32[step], rel=2e-2), (amp, step)
        assert losses[3] < losses[1], (amp, losses)  # it learns
