"""``--skip-bad-samples FILE``: the listed samples leave the fine-tuning and pre-training datasets, said aloud."""

import logging

import pytest

from unim2ae.config import ConfigError
from unim2ae.downstream import run_config as frc
from unim2ae.train.run_config import DataSource, select_keyframes


def test_skip_list_leaves_out_exactly_the_listed_keyframes(ft_synth_index, ft_synth_root, tmp_path, caplog):
    tokens = [k.token for k in ft_synth_index.keyframes]
    listed = tmp_path / "bad.txt"
    listed.write_text(f"# from check-data\n{tokens[0]}  points: out of range\n")
    source = DataSource(root=str(ft_synth_root), skip_samples=str(listed))
    with caplog.at_level(logging.WARNING, logger="unim2ae.data"):
        kept = select_keyframes(ft_synth_index, source)
    assert [k.token for k in kept] == tokens[1:]
    assert "1" in caplog.text  # the count left out is logged, never silent
    cfg = frc.resolve("tiny", source)
    assert [k.token for k in frc.keyframes_of(cfg, index=ft_synth_index)] == tokens[1:]
    assert len(select_keyframes(ft_synth_index, DataSource(root=str(ft_synth_root)))) == len(tokens)


def test_skip_list_that_leaves_nothing_is_a_config_error(ft_synth_index, ft_synth_root, tmp_path):
    listed = tmp_path / "all.txt"
    listed.write_text("\n".join(k.token for k in ft_synth_index.keyframes) + "\n")
    with pytest.raises(ConfigError, match="after leaving out"):
        select_keyframes(ft_synth_index, DataSource(root=str(ft_synth_root), skip_samples=str(listed)))
