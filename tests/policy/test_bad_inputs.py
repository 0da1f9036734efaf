"""Bad input raises an error that names the field (or file), the expected form and what came; nothing is
clamped. numpy observations are converted by the preprocessor."""

import json

import numpy as np
import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.factory import make_pre_post_processors

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

from .helpers import task_in_workspace, tiny_config


@pytest.fixture
def select(make_policy, tiny_dataset_stats):
    policy = make_policy()
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)

    def _select(observation):
        with torch.inference_mode():
            return policy.select_action(preprocessor(observation))

    return _select


@pytest.fixture
def observation(tiny_dataset_stats):
    return task_in_workspace(tiny_dataset_stats, batch=2)


@pytest.mark.parametrize("key", [OBS_STATE, OBS_GOAL, OBS_POINT_CLOUD])
def test_a_missing_key_is_named(select, observation, key):
    del observation[key]
    with pytest.raises(ValueError, match=f"{key}: expected .* got no such key"):
        select(observation)


@pytest.mark.parametrize(
    ("key", "shape"),
    [
        (OBS_STATE, (2, 7)),
        (OBS_GOAL, (3, 9)),
        (OBS_POINT_CLOUD, (2, 10, 2)),
        (OBS_POINT_CLOUD_MASK, (2, 11)),
    ],
)
def test_a_wrong_shape_is_named_with_the_expected_and_the_received_shape(select, observation, key, shape):
    observation[key] = torch.zeros(shape)
    with pytest.raises(ValueError, match=rf"{key}: expected shape .* got \({shape[0]}, {shape[1]}"):
        select(observation)


@pytest.mark.parametrize("key", [OBS_STATE, OBS_GOAL, OBS_POINT_CLOUD])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_inf_is_rejected(select, observation, key, bad):
    observation[key][1, 0] = bad
    with pytest.raises(ValueError, match=f"{key}: expected finite values, got NaN or inf"):
        select(observation)


def test_a_mask_that_is_not_zero_or_one_is_rejected(select, observation):
    observation[OBS_POINT_CLOUD_MASK][0, 0] = 0.5
    with pytest.raises(ValueError, match=f"{OBS_POINT_CLOUD_MASK}: expected values 0"):
        select(observation)


def test_a_goal_equal_to_the_start_is_rejected(select, observation):
    observation[OBS_GOAL] = observation[OBS_STATE].clone()
    with pytest.raises(ValueError, match=f"{OBS_GOAL}: expected a goal different from the start"):
        select(observation)


def test_a_goal_outside_the_training_workspace_is_rejected(select, observation, tiny_dataset_stats):
    high = torch.as_tensor(tiny_dataset_stats[ACTION]["max"]).float()
    observation[OBS_GOAL][0, 2] = high[2] + 0.2
    with pytest.raises(ValueError, match=f"{OBS_GOAL}: expected a goal position inside the training workspace"):
        select(observation)


def test_a_goal_just_inside_the_margin_is_accepted(select, observation, tiny_dataset_stats):
    high = torch.as_tensor(tiny_dataset_stats[ACTION]["max"]).float()
    observation[OBS_GOAL][:, 2] = high[2] + 0.04
    assert torch.isfinite(select(observation)).all()


def test_a_policy_without_dataset_statistics_refuses_to_plan(observation):
    policy = CapePolicy(tiny_config())
    with pytest.raises(ValueError, match="action_min/action_max: expected the dataset's action statistics"):
        policy.select_action(dict(observation.items()))


@pytest.mark.parametrize("other", [DiffusionConfig, ACTConfig])
def test_loading_a_checkpoint_of_another_policy_type_raises(tmp_path, other):
    other(device="cpu", push_to_hub=False)._save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["type"] != "cape"
    with pytest.raises(ValueError, match="expected a checkpoint of policy type 'cape'"):
        CapePolicy.from_pretrained(tmp_path)
    with pytest.raises(ValueError, match="expected a checkpoint of policy type 'cape'"):
        CapeConfig.from_pretrained(tmp_path)


def test_building_the_policy_from_another_policy_config_raises(tmp_path):
    other = PreTrainedConfig.get_choice_class("act")(device="cpu", push_to_hub=False)
    with pytest.raises(ValueError, match="expected a CapeConfig"):
        CapePolicy(other)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("planner", "rrt", "planner: expected one of"),
        ("prior_resampling", "cubic", "prior_resampling: expected one of"),
        ("delta", 0, "delta: expected 1 <= delta"),
        ("m", 40, "m: expected 1 <= m"),
        ("guidance_scale", -1.0, "guidance_scale: expected lambda >= 0"),
        ("horizon", 30, "horizon: expected a multiple"),
    ],
)
def test_invalid_settings_are_rejected_by_the_config(field, value, message):
    with pytest.raises(ValueError, match=message):
        CapeConfig(device="cpu", **{field: value})


def _save_checkpoint(policy, stats, directory):
    policy.save_pretrained(directory)
    preprocessor, postprocessor = make_cape_pre_post_processors(policy.config, dataset_stats=stats)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_checkpoint_with_non_finite_weights_is_refused_at_load_time(make_policy, tiny_dataset_stats, tmp_path, bad):
    policy = make_policy()
    with torch.no_grad():
        next(policy.model.unet.parameters()).view(-1)[0] = bad
    _save_checkpoint(policy, tiny_dataset_stats, tmp_path)
    with pytest.raises(ValueError, match=r"model\.safetensors: expected finite weights, got NaN or inf in 'model\.unet"):
        CapePolicy.from_pretrained(tmp_path)


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize(
    ("file", "damage", "error", "message"),
    [
        ("model.safetensors", _truncate, ValueError, "expected a safetensors file, got a truncated or corrupt one"),
        ("model.safetensors", lambda p: p.write_bytes(b"not a tensor file"), ValueError, "expected a safetensors file"),
        ("model.safetensors", lambda p: p.unlink(), FileNotFoundError, "expected the policy's weights, got no such"),
        ("config.json", lambda p: p.write_text("{planner: cape"), ValueError, "expected the policy config as JSON"),
        ("policy_preprocessor.json", lambda p: p.write_text("{"), ValueError, "expected a readable json processor"),
        ("policy_postprocessor_step_0_unnormalizer_processor.safetensors", _truncate, ValueError,
         "expected a readable safetensors processor file"),
    ],
)
def test_a_damaged_checkpoint_file_is_named_with_what_is_wrong(
    make_policy, tiny_dataset_stats, tmp_path, file, damage, error, message
):
    _save_checkpoint(make_policy(), tiny_dataset_stats, tmp_path)
    damage(tmp_path / file)
    with pytest.raises(error, match=f"{tmp_path / file}: {message}"):
        CapePolicy.from_pretrained(tmp_path)


def test_a_missing_processor_file_is_named_when_the_processors_load(make_policy, tiny_dataset_stats, tmp_path):
    _save_checkpoint(make_policy(), tiny_dataset_stats, tmp_path)
    (tmp_path / "policy_preprocessor.json").unlink()
    policy = CapePolicy.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="policy_preprocessor.json"):
        make_pre_post_processors(policy.config, pretrained_path=str(tmp_path))


@pytest.mark.parametrize("batched", [True, False])
def test_numpy_observations_are_converted_by_the_preprocessor(make_policy, tiny_dataset_stats, batched):
    policy = make_policy()
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    observation = {key: value.numpy() for key, value in task_in_workspace(tiny_dataset_stats, batch=1).items()}
    if not batched:  # a user's loop over one env passes (9,), (P, 3), (P,)
        observation = {key: value[0] for key, value in observation.items()}
    with torch.inference_mode():
        action = policy.select_action(preprocessor(observation))
    assert action.shape == (1, 9) and torch.isfinite(action).all()


def test_a_non_numeric_array_given_to_the_preprocessor_is_refused_naming_the_key(make_policy, tiny_dataset_stats):
    policy = make_policy()
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    observation = task_in_workspace(tiny_dataset_stats, batch=1)
    observation[OBS_GOAL] = np.array(["a"] * 9)
    with pytest.raises(ValueError, match=f"{OBS_GOAL}: expected a numeric tensor or numpy array, got ndarray"):
        preprocessor(observation)


def test_numpy_given_to_select_action_directly_is_refused_pointing_to_the_preprocessor(make_policy, observation):
    with pytest.raises(ValueError, match=f"{OBS_STATE}: expected a tensor .* got ndarray; pass the observation through"):
        make_policy().select_action({key: value.numpy() for key, value in observation.items()})


@pytest.mark.parametrize(
    "rotation", [[1.0, 0.0, 0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, -1.0, 0.0, 0.0]]
)
def test_a_goal_whose_rotation_has_zero_or_parallel_columns_is_refused(select, observation, rotation):
    observation[OBS_GOAL][1, 3:] = torch.tensor(rotation)
    with pytest.raises(ValueError, match=f"{OBS_GOAL}: expected a 6-D rotation with two non-zero, non-parallel"):
        select(observation)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [({"delta": 99}, "delta: expected 1 <= delta"), ({"guidance_space": "metrik"}, "guidance_space: expected one of"),
     ({"guidnce_scale": 0.1}, "overrides: expected fields of CapeConfig, got 'guidnce_scale'")],
)
def test_evaluation_overrides_go_through_the_config_checks(make_policy, tiny_dataset_stats, tmp_path, overrides, message):
    from lerobot_cape.evaluation.runner import load_policy

    _save_checkpoint(make_policy(), tiny_dataset_stats, tmp_path)
    with pytest.raises(ValueError, match=message):
        load_policy(tmp_path, None, overrides)
