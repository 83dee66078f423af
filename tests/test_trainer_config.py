"""The trainer's schedule-length rule, on the real ipens-lite optimizer configs."""

import pytest

from ipens_plugin.method_configs.ipens_methods import LITE_STEPS, ipens_lite_trainer_config
from ipens_plugin.trainer import extend_schedules_to


def test_named_schedules_follow_a_longer_run_and_others_stay():
    config = ipens_lite_trainer_config()
    camera_steps = config.optimizers["camera_opt"]["scheduler"].max_steps
    extend_schedules_to(config.optimizers, config.schedules_follow_iterations, 12345)
    assert config.optimizers["fields"]["scheduler"].max_steps == 12345
    assert config.optimizers["proposal_networks"]["scheduler"].max_steps == 12345
    assert config.optimizers["camera_opt"]["scheduler"].max_steps == camera_steps


def test_a_shorter_run_keeps_the_presets_schedule():
    config = ipens_lite_trainer_config()
    extend_schedules_to(config.optimizers, config.schedules_follow_iterations, 300)
    assert config.optimizers["fields"]["scheduler"].max_steps == LITE_STEPS


def test_unknown_group_is_named_in_the_error():
    config = ipens_lite_trainer_config()
    with pytest.raises(ValueError, match="'feilds'"):
        extend_schedules_to(config.optimizers, ("feilds",), 100)
