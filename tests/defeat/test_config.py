import pytest

from defeat.config import DEFAULTS, ConfigError, load_config, validate


def test_defaults_validate_and_fill():
    cfg = validate({})
    assert cfg == validate(DEFAULTS)
    assert cfg["loss"]["alpha"] == 0.85 and cfg["loss"]["margin"] == 0.5
    assert cfg["loss"]["smooth_weight"] == 0.001 and cfg["loss"]["n_negatives"] == 10


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"unknown config key 'train\.lrr'"):
        validate({"train": {"lrr": 1.0}})


def test_wrong_type_is_named():
    with pytest.raises(ConfigError, match=r"'train\.batch_size' must be an integer"):
        validate({"train": {"batch_size": "four"}})
    with pytest.raises(ConfigError, match=r"'model\.use_features' must be true/false"):
        validate({"model": {"use_features": 1}})


def test_size_must_divide_by_32():
    with pytest.raises(ConfigError, match="divisible by 32"):
        validate({"data": {"size": [100, 320]}})


def test_overrides_parse_yaml_values(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 0.001\n")
    cfg = load_config(path, ["train.lr=3e-4", "model.use_features=false", "data.size=[64, 192]"])
    assert cfg["train"]["lr"] == pytest.approx(3e-4)
    assert cfg["model"]["use_features"] is False
    assert cfg["data"]["size"] == [64, 192]
    with pytest.raises(ConfigError, match=str(path)):
        load_config(path, ["trian.lr=1"])


def test_override_needs_equals():
    with pytest.raises(ConfigError, match="key.sub=value"):
        load_config(None, ["train.lr"])


def test_missing_file():
    with pytest.raises(ConfigError, match="not found"):
        load_config("/nonexistent/config.yaml")


def test_values_are_checked_against_the_schema_types():
    """Lists hold what their fields say; choices are the schema's options; numbers written as text pass."""
    with pytest.raises(ConfigError, match=r"'data\.sequences\[1\]' must be text"):
        validate({"data": {"sequences": ["a", 3]}})
    with pytest.raises(ConfigError, match=r"'model\.feat_blocks' must be a list of 4"):
        validate({"model": {"feat_blocks": [1, 2, 3]}})
    with pytest.raises(ConfigError, match=r"'loss\.mining' must be one of"):
        validate({"loss": {"mining": "both"}})
    with pytest.raises(ConfigError, match=r"'cross_domain\.runs\[0\]' must be a list of 2"):
        validate({"cross_domain": {"runs": [["a", "b", "c"]]}})
    assert validate({"train": {"lr": "3e-4"}})["train"]["lr"] == pytest.approx(3e-4)


def test_checkpoint_compatibility_reads_missing_keys_as_defaults_and_ignores_featnet_without_it():
    from defeat.checkpoint import IncompatibleCheckpoint, check_compatible
    from defeat.config import DEFAULTS, load_config

    cfg = load_config(None)
    # a checkpoint written before the key: load_checkpoint resolves its config with validate
    old = validate({"model": {k: v for k, v in DEFAULTS["model"].items() if k != "feat_local"}})
    check_compatible(old, cfg, "old.pt")
    with pytest.raises(IncompatibleCheckpoint, match="feat_local"):
        check_compatible(old, load_config(None, ["model.feat_local=true"]), "old.pt")
    nofeat = validate({"model": {**old["model"], "use_features": False}})
    check_compatible(nofeat, load_config(None, ["model.use_features=false", "model.feat_local=true"]), "nofeat.pt")


@pytest.mark.parametrize("key", ["known_warp_polarity", "known_warp_shadows", "known_warp_materials"])
def test_known_warp_chances_must_lie_in_the_unit_interval(key):
    assert validate({"loss": {key: 0.5}})["loss"][key] == 0.5
    with pytest.raises(ConfigError, match=rf"'loss\.{key}' is a chance in \[0, 1\]"):
        validate({"loss": {key: 1.5}})


def test_layout_weight_is_not_negative():
    assert validate({})["loss"]["layout_weight"] == 0.0
    with pytest.raises(ConfigError, match=r"'loss\.layout_weight' must be >= 0"):
        validate({"loss": {"layout_weight": -0.1}})


def test_other_image_margin_is_positive_or_null():
    assert validate({})["loss"]["other_image_margin"] is None
    assert validate({"loss": {"other_image_margin": 1.0}})["loss"]["other_image_margin"] == 1.0
    with pytest.raises(ConfigError, match=r"'loss\.other_image_margin' must be > 0"):
        validate({"loss": {"other_image_margin": 0.0}})


def test_camera_light_needs_sequences_not_a_split():
    with pytest.raises(ConfigError, match="data.camera_light"):
        validate({"data": {"sequences": [], "split": "splits/eigen_zhou/train_files.txt", "camera_light": True}})
