"""config/predictor.yaml states every node parameter with its default (node.PARAMETERS)."""
from pathlib import Path

import yaml

from tie_ros.node import PARAMETERS

YAML = Path(__file__).resolve().parent.parent / "config" / "predictor.yaml"


def test_predictor_yaml_lists_every_parameter_at_its_default():
    values = yaml.safe_load(YAML.read_text())["predictor"]["ros__parameters"]
    assert sorted(values) == sorted(PARAMETERS)
    for name, (default, _help, _range) in PARAMETERS.items():
        assert values[name] == default and type(values[name]) is type(default), name
