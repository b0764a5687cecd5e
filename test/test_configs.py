"""Config dataclasses: overrides converted to the key's type and checked, every key listed."""
import pytest

from tie_ros.tools import train
from tie_ros.core.configs import ConfigError, describe, from_dict, parse_overrides
from tie_ros.sim.rollout import PhysicsConfig


def load(*overrides):
    return train.load_config(None, "data/x", list(overrides))


def test_overrides_take_the_keys_type():
    cfg = load("lr=2e-4", "epochs=3", "model.radius=4e-2", "model.boundary_features=true",
               "physics.constraints=none", "grad_clip=1")
    assert cfg.lr == 2e-4 and isinstance(cfg.lr, float)          # YAML reads 2e-4 as a string
    assert cfg.epochs == 3 and isinstance(cfg.epochs, int)
    assert cfg.model.radius == 0.04 and cfg.model.boundary_features is True
    assert cfg.physics == PhysicsConfig(constraints="none")
    assert isinstance(cfg.grad_clip, float)
    assert load().model.radius is None                            # the dataset's, unless set


@pytest.mark.parametrize("override, message", [
    ("lr=fast", "config key 'lr' must be float, got 'fast'"),
    ("epochs=2.5", "config key 'epochs' must be int"),
    ("model.hidden=wide", "config key 'model.hidden' must be int"),
    ("model=3", "config key 'model' is a section"),
    ("model.widht=3", "unknown config key 'model.widht'"),
    ("physics.constraints=soft", "constraints must be one of none, project"),
    ("model.boundary_features=maybe", "config key 'model.boundary_features' must be bool"),
])
def test_bad_overrides_are_one_line_errors_naming_the_key(override, message):
    with pytest.raises(ConfigError) as info:
        load(override)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_train_help_lists_every_key_with_default_and_meaning(capsys):
    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = capsys.readouterr().out
    keys = [line.split("=")[0].strip() for line in describe(train.TrainConfig)]
    assert "lr" in keys and "model.hidden" in keys and "physics.constraints" in keys and "max_minutes" in keys
    for line in describe(train.TrainConfig):
        assert line in text and "#" in line, line                 # a meaning for each


def test_parse_overrides_and_from_dict_roundtrip():
    assert parse_overrides(["a=1", "b=x y"]) == {"a": 1, "b": "x y"}
    with pytest.raises(ConfigError, match="key=value"):
        parse_overrides(["nokey"])
    cfg = from_dict(train.TrainConfig, {"model": {"hidden": 32.0}})
    assert cfg.model.hidden == 32 and isinstance(cfg.model.hidden, int)
