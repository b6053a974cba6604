"""Strict configuration: unknown keys and wrong types are errors that name the key."""

import json
import os
import subprocess
import sys

import pytest

from imitator.model.baselines.config import BaselineConfig
from imitator.model.config import AdaptConfig, ModelConfig, TrainConfig
from imitator.model.config_io import ConfigError


@pytest.mark.parametrize("cls", [ModelConfig, TrainConfig, AdaptConfig, BaselineConfig])
def test_round_trip_through_json(cls):
    c = cls()
    assert cls.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_unknown_key_is_an_error_with_a_suggestion():
    with pytest.raises(ConfigError, match=r"unknown key 'stage1_step' \(did you mean 'stage1_steps'\?\)"):
        AdaptConfig.from_dict({"stage1_step": 5})


@pytest.mark.parametrize(
    "over, msg",
    [
        ({"lr_style": "1e-2"}, r"AdaptConfig\.lr_style: expected float, got str"),
        ({"stage1_steps": 5.5}, r"AdaptConfig\.stage1_steps: expected int"),
        ({"stage1_steps": True}, r"AdaptConfig\.stage1_steps: expected int"),
    ],
)
def test_wrong_types_are_errors(over, msg):
    with pytest.raises(ConfigError, match=msg):
        AdaptConfig.from_dict(over)


def test_values_are_typed():
    c = AdaptConfig.from_dict({"lr_style": 1, "stage1_steps": 5})
    assert c.lr_style == 1.0 and isinstance(c.lr_style, float) and c.stage1_steps == 5
    t = TrainConfig.from_dict({"speed_range": [0.8, 1.2]})
    assert t.speed_range == (0.8, 1.2)
    with pytest.raises(ConfigError, match="expected 2 values"):
        TrainConfig.from_dict({"speed_range": [0.8]})
    assert ModelConfig.from_dict({"wav2vec2_path": None}).wav2vec2_path is None
    with pytest.raises(ConfigError, match="expected a JSON object"):
        AdaptConfig.from_dict([1, 2])


def test_serve_refuses_a_bad_adapt_config(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("IMITATOR_")}
    env.update(IMITATOR_DATA_DIR=str(tmp_path), IMITATOR_ADAPT_CONFIG='{"stage1_step": 5}')
    r = subprocess.run([sys.executable, "-m", "imitator", "serve"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "IMITATOR_ADAPT_CONFIG" in r.stderr and "stage1_step" in r.stderr and "stage1_steps" in r.stderr


def test_video_enrolment_adapts_the_basis_less_unless_the_service_says_otherwise():
    from imitator.enrolment.pipeline import VIDEO_ADAPT_CONFIG, adapt_config_for
    from imitator.model.config import AdaptConfig

    assert adapt_config_for(False, None) == {}  # meshes: AdaptConfig's defaults
    video = adapt_config_for(True, None)
    assert video == VIDEO_ADAPT_CONFIG and video["lr_basis"] < AdaptConfig().lr_basis
    assert AdaptConfig.from_dict(video).lr_basis == VIDEO_ADAPT_CONFIG["lr_basis"]  # a valid AdaptConfig
    # the service's own settings win, and are kept whole
    assert adapt_config_for(True, {"lr_basis": 1e-4, "stage2_steps": 5}) == {"lr_basis": 1e-4, "stage2_steps": 5}
    assert adapt_config_for(True, {"stage2_steps": 5}) == {**VIDEO_ADAPT_CONFIG, "stage2_steps": 5}
