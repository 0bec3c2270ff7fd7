"""``unim2ae import-official``: an official-layout detector checkpoint becomes a run that ``evaluate --checkpoint``
reads; the official pre-training export becomes an ``unim2ae export`` that ``--init`` loads."""

from __future__ import annotations

import json

import torch
from interop_mirror import OfficialTransFusionLSST, official_convert, randomized
from test_interop_pretrain import official_pretraining_state_dict

from unim2ae.cli import main
from unim2ae.downstream.detection.inference import load_detector
from unim2ae.downstream.detection.model import Detector, DetectorConfig
from unim2ae.downstream.init import load_pretrained
from unim2ae.downstream.interop import official_detector_state_dict_to_ours
from unim2ae.presets import tiny
from unim2ae.train.export import read_manifest


def test_import_a_detector_then_evaluate_it(ft_synth_root, tmp_path, capsys):
    sd = randomized(OfficialTransFusionLSST(DetectorConfig.tiny()).state_dict(), seed=5)
    path = tmp_path / "official_det.pth"
    torch.save({"meta": {"epoch": 20}, "state_dict": sd}, path)
    run = tmp_path / "imported"
    assert main(["import-official", str(path), "--out", str(run), "--preset", "tiny"]) == 0
    report = json.loads((run / "import.json").read_text())
    assert report["missing"] == [] and report["unmapped"] == []
    cfg, model, ck = load_detector(run)
    want, _ = official_detector_state_dict_to_ours(sd, Detector(cfg.model))
    got = model.state_dict()
    assert set(want) == set(got) and all(torch.equal(got[k], v) for k, v in want.items())
    scene = json.loads((ft_synth_root / "v1.0-mini" / "scene.json").read_text())[0]["name"]
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run), "--data", str(ft_synth_root), "--version", "v1.0-mini",
                 "--scenes", scene, "--out", str(tmp_path / "eval")]) == 0
    assert "NDS:" in capsys.readouterr().out
    assert main(["import-official", str(path), "--out", str(run), "--preset", "tiny"]) == 1  # a run is there


def test_import_the_pretraining_export_for_init(tmp_path):
    export = official_convert(official_pretraining_state_dict(tiny()))
    src = tmp_path / "unim2ae-pre.pth"
    torch.save({"state_dict": export}, src)
    out = tmp_path / "encoders.safetensors"
    assert main(["import-official", str(src), "--out", str(out), "--preset", "tiny"]) == 0
    manifest = read_manifest(out)
    assert set(manifest["parts"]) == {"lidar_vfe", "lidar_sst_encoder", "camera_swin", "mmim"}
    assert "mmim.level_encoding.weight" in json.loads(out.with_suffix(".import.json").read_text())["missing"]
    report = load_pretrained(Detector(DetectorConfig.tiny()), out)
    assert report.missing == () and {k.split(".")[1] for k in report.loaded} == {"vfe", "encoder"}
    assert main(["import-official", str(src), "--out", str(tmp_path / "dir")]) == 1  # exports go to .safetensors
    junk = tmp_path / "junk.pth"
    torch.save({"state_dict": {"foo.bar": torch.zeros(1)}}, junk)
    assert main(["import-official", str(junk), "--out", str(tmp_path / "x.safetensors")]) == 1
