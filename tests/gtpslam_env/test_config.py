"""Configuration validation: unknown keys and bad values are named in the error."""

import pytest

from gtpslam_env import ConfigError, default_config, validate_config
from gtpslam_env.config import horizon


def test_defaults_are_valid_and_cover_one_km():
    config = validate_config()
    assert config == default_config()
    assert horizon(config) == 166
    assert len(config["start_lanes"]) == 4


def test_overrides_are_applied_and_not_shared():
    overrides = {"noise_std": 0.5, "start_offsets": [0.0, 10.0, 20.0, 30.0]}
    config = validate_config(overrides)
    assert config["noise_std"] == 0.5
    config["start_offsets"].append(1.0)
    assert overrides["start_offsets"] == [0.0, 10.0, 20.0, 30.0]


def test_unknown_key_suggests_the_closest():
    with pytest.raises(ConfigError, match=r"unknown config key 'nosie_std'; did you mean 'noise_std'"):
        validate_config({"nosie_std": 0.1})


@pytest.mark.parametrize(
    "key, value, expected",
    [
        ("noise_std", float("nan"), "finite"),
        ("noise_std", -1.0, "> 0"),
        ("noise_std", "0.1", "a number"),
        ("lanes_count", 2.5, "an integer"),
        ("known_initial_states", "some", "'ego', 'all'"),
        ("process_noise_std", [0.1, 0.1], "a list of 3"),
        ("lane_changes", [[0, 10]], "triples"),
        ("sensing_range", 0.0, "None or a number > 0"),
        ("terminate_on_collision", 1, "True or False"),
    ],
)
def test_bad_values_name_key_value_and_expectation(key, value, expected):
    with pytest.raises(ConfigError) as info:
        validate_config({key: value})
    message = str(info.value)
    assert repr(key) in message and repr(value) in message and expected in message


def test_inconsistent_vehicle_lists_are_rejected():
    with pytest.raises(ConfigError, match="start_offsets.*2 entries.*4"):
        validate_config({"start_offsets": [0.0, 1.0]})
    with pytest.raises(ConfigError, match="lane 3"):
        validate_config({"start_lanes": [0, 1, 2, 3]})
    with pytest.raises(ConfigError, match="vehicle 7"):
        validate_config({"lane_changes": [[7, 10, 1]]})
    with pytest.raises(ConfigError, match="observer"):
        validate_config({"observer": 4})


def test_non_mapping_config_is_rejected():
    with pytest.raises(ConfigError, match="must be a dict"):
        validate_config([("noise_std", 0.1)])


@pytest.mark.parametrize(
    ("old", "new"), [("nash", "open-loop"), ("nash-feedback", "feedback"), ("nash-receding", "receding")]
)
def test_the_opponents_old_names_map_to_the_driver_behaviours_with_a_warning(old, new):
    with pytest.warns(DeprecationWarning, match=f"is now '{new}'"):
        assert validate_config({"opponent": old})["opponent"] == new
    assert validate_config({"opponent": new})["opponent"] == new  # today's name, silently
