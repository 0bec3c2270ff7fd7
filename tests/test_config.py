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


@dataclass(frozen=True)
class Linked:
    """Two values that must agree (like the last VFE channel and the SST width)."""

    width: int = 32
    channels: tuple[int, ...] = (16, 32)

    def __post_init__(self):
        if self.channels[-1] != self.width:
            raise ValueError(f"last channel {self.channels[-1]} must equal width {self.width}")


@dataclass(frozen=True)
class Holder:
    linked: Linked = field(default_factory=Linked)


@pytest.mark.parametrize("order", [0, 1])
def test_overrides_that_change_together_apply_in_any_order(order):
    items = ["linked.channels=[16,64]", "linked.width=64"]
    cfg = apply_overrides(Holder(), items if order == 0 else items[::-1])
    assert cfg.linked == Linked(64, (16, 64))
    assert Holder().linked.width == 32  # original untouched


def test_overrides_that_contradict_are_a_config_error_naming_them():
    with pytest.raises(ConfigError, match="linked.width.*last channel 32 must equal width 64"):
        apply_overrides(Holder(), ["linked.width=64"])
    with pytest.raises(ConfigError, match="linked.*last channel"):  # also from a file / dict
        from_dict(Holder, {"linked": {"width": 8}})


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


# ---- named presets: one list, every kind, unknown names are errors ----------------------------------
def _preset_kinds():
    from unim2ae.data.config import DataConfig
    from unim2ae.data.detection.config import DetectionDataConfig
    from unim2ae.downstream.bev import BEVDecoderConfig
    from unim2ae.downstream.detection.head import TransFusionHeadConfig
    from unim2ae.models.camera.config import CameraConfig
    from unim2ae.models.fusion.config import FusionConfig
    from unim2ae.models.lidar.config import LidarConfig
    from unim2ae.train.config import TrainConfig

    return (LidarConfig, CameraConfig, FusionConfig, DataConfig, TrainConfig, DetectionDataConfig,
            BEVDecoderConfig, TransFusionHeadConfig)


@pytest.mark.parametrize("cls", _preset_kinds(), ids=lambda c: c.__name__)
def test_every_preset_kind_has_every_name_as_a_no_argument_classmethod(cls):
    import inspect

    from unim2ae.config import PRESETS, UnknownPresetError, preset_of

    built = {}
    for name in PRESETS:
        ctor = getattr(cls, name)
        assert inspect.ismethod(ctor) and ctor.__self__ is cls, f"{cls.__name__}.{name} is not a classmethod"
        assert not inspect.signature(ctor).parameters, f"{cls.__name__}.{name}() takes arguments"
        built[name] = preset_of(cls, name)
        assert type(built[name]) is cls and built[name] == ctor()
    assert built["paper"] != built["tiny"]
    with pytest.raises(UnknownPresetError, match=rf"unknown {cls.__name__} preset 'huge'; known: paper, tiny"):
        preset_of(cls, "huge")


@pytest.mark.parametrize("kind", ["model", "data", "train", "run", "resolve"])
def test_an_unknown_preset_name_is_an_error_for_every_kind(kind):
    from unim2ae import presets
    from unim2ae.config import UnknownPresetError
    from unim2ae.train import config as train_config
    from unim2ae.train import run_config as rc

    resolve = {
        "model": presets.preset,
        "data": rc.data_preset,  # used to fall back to paper silently
        "train": train_config.train_preset,
        "run": rc.run_preset,
        "resolve": lambda name: rc.resolve(name, rc.DataSource()),
    }[kind]
    for bad in ("huge", "Tiny", "", "paper "):
        with pytest.raises(UnknownPresetError) as e:
            resolve(bad)
        assert f"preset {bad!r}; known: paper, tiny" in str(e.value)
        assert isinstance(e.value, ConfigError) and isinstance(e.value, KeyError)


def test_a_preset_is_the_same_name_in_every_section():
    from unim2ae import presets
    from unim2ae.config import PRESETS
    from unim2ae.data.config import DataConfig
    from unim2ae.models.camera.config import CameraConfig
    from unim2ae.models.fusion.config import FusionConfig
    from unim2ae.models.lidar.config import LidarConfig
    from unim2ae.train import run_config as rc
    from unim2ae.train.config import TrainConfig

    assert presets.paper() == presets.preset("paper") and presets.tiny() == presets.preset("tiny")
    for name in PRESETS:
        run = rc.run_preset(name)
        assert run.preset == name and run.model == presets.preset(name)
        assert run.model.lidar == getattr(LidarConfig, name)() and run.model.camera == getattr(CameraConfig, name)()
        assert run.model.fusion == getattr(FusionConfig, name)()
        assert run.data == getattr(DataConfig, name)() and run.train == getattr(TrainConfig, name)()


def test_a_run_config_naming_an_unknown_preset_is_refused_on_load():
    from unim2ae.train import run_config as rc

    text = rc.dumps(rc.run_preset("tiny"))
    assert rc.loads(text).preset == "tiny"
    with pytest.raises(ConfigError, match=r"where\.yaml: unknown run preset 'huge'; known: paper, tiny"):
        rc.loads(text.replace("preset: tiny", "preset: huge"), "where.yaml")


# ---- constants stated once ----------------------------------------------------------------------------
def test_shared_constants_come_from_one_definition():
    from dataclasses import replace

    from unim2ae.data.batch import POINT_FEATURES
    from unim2ae.data.config import IMAGE_STRIDE, REFERENCE_IMAGE_WIDTH, DataConfig
    from unim2ae.data.nuscenes import CAMERAS
    from unim2ae.models.camera.config import CameraConfig
    from unim2ae.models.fusion.config import FusionConfig
    from unim2ae.models.lidar.config import LidarConfig
    from unim2ae.ops.window_attention import DEFAULT_BUCKETS
    from unim2ae.train import run_config as rc

    assert LidarConfig.paper().point_features == len(POINT_FEATURES) == 5
    assert LidarConfig.paper().buckets == DEFAULT_BUCKETS
    assert FusionConfig.paper().num_cameras == FusionConfig.tiny().num_cameras == len(CAMERAS) == 6
    # the data pipeline's image contract is the camera encoder's final stride, in both presets
    assert CameraConfig.paper().stride == CameraConfig.tiny().stride == IMAGE_STRIDE == 32
    DataConfig(image_size=(3 * IMAGE_STRIDE, 5 * IMAGE_STRIDE))
    with pytest.raises(ValueError, match=f"multiples of {IMAGE_STRIDE}"):
        DataConfig(image_size=(3 * IMAGE_STRIDE, 5 * IMAGE_STRIDE + IMAGE_STRIDE // 2))
    # the presets' resize factors are for REFERENCE_IMAGE_WIDTH-px images: that width leaves them alone
    tiny = DataConfig.tiny()
    assert tiny.for_source_width(REFERENCE_IMAGE_WIDTH) == tiny
    half = tiny.for_source_width(REFERENCE_IMAGE_WIDTH // 2)
    assert half.resize_lim == pytest.approx(tuple(2 * r for r in tiny.resize_lim))
    assert half == replace(tiny, resize_lim=half.resize_lim, test_resize=2 * tiny.test_resize)
    src = rc.DataSource()
    assert rc.resolve("tiny", src, source_width=REFERENCE_IMAGE_WIDTH).data == tiny
    assert rc.resolve("tiny", src, source_width=REFERENCE_IMAGE_WIDTH // 2).data == half


def test_literal_overrides_spelled_like_yaml_booleans():
    """``--train.amp=off`` must mean the literal "off", not YAML's False."""
    from unim2ae.config import ConfigError, apply_overrides
    from unim2ae.train.run_config import run_preset

    cfg = apply_overrides(run_preset("tiny"), ["train.amp=off", "train.deterministic=on"])
    assert cfg.train.amp == "off" and cfg.train.deterministic == "on"
    with pytest.raises(ConfigError, match="not one of"):
        apply_overrides(run_preset("tiny"), ["train.amp=yes"])
