from dataclasses import dataclass, field

import pytest

from unim2ae.config import ConfigError, apply_overrides, dump_yaml, from_dict, load_yaml, to_dict


@dataclass(frozen=True)
class Inner:
    ratio: float = 0.7
    sizes: tuple[int, int, int] = (200, 200, 2)
    name: str = "sst"
    exact: bool = False


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    steps: int = 10
    lr: float | None = None


def test_override_types_and_nesting():
    cfg = apply_overrides(Outer(), ["inner.ratio=0.5", "--steps=3", "inner.sizes=[1,2,3]", "inner.exact=true"])
    assert cfg.inner.ratio == 0.5 and cfg.steps == 3 and cfg.inner.sizes == (1, 2, 3) and cfg.inner.exact
    assert Outer().inner.ratio == 0.7  # original untouched
    assert apply_overrides(Outer(), ["lr=1e-4"]).lr == pytest.approx(1e-4)
    assert apply_overrides(Outer(), ["lr=null"]).lr is None


@pytest.mark.parametrize(
    "bad", ["inner.ratoi=0.5", "steps=abc", "inner.sizes=[1,2]", "steps", "inner.exact=maybe", "steps.x=1"]
)
def test_override_errors_name_the_key(bad):
    with pytest.raises(ConfigError) as e:
        apply_overrides(Outer(), [bad])
    assert bad.split("=")[0].split(".")[0] in str(e.value) or "key.path=value" in str(e.value)


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(Outer(), ["inner.name=x", "steps=7"])
    dump_yaml(cfg, tmp_path / "c.yaml")
    assert load_yaml(Outer, tmp_path / "c.yaml") == cfg
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_yaml_unknown_key_names_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("inner: {ratio: 0.5, what: 1}\n")
    with pytest.raises(ConfigError, match="bad.yaml.*what"):
        load_yaml(Outer, p)
