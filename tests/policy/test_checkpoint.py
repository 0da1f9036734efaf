"""Checkpoints round-trip exactly, and the model card names the planner settings (generated offline)."""

import json

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors

from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

from .helpers import task_in_workspace


def _save(policy, stats, directory):
    policy.save_pretrained(directory)
    preprocessor, postprocessor = make_cape_pre_post_processors(policy.config, dataset_stats=stats)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)


def test_save_and_load_round_trip_weights_statistics_and_config_exactly(make_policy, tiny_dataset_stats, tmp_path):
    policy = make_policy(planner="mpd_refine", guidance_scale=0.3)
    _save(policy, tiny_dataset_stats, tmp_path)
    assert {"config.json", "model.safetensors"} <= {p.name for p in tmp_path.iterdir()}
    loaded = CapePolicy.from_pretrained(tmp_path)
    original_state, loaded_state = policy.state_dict(), loaded.state_dict()
    assert original_state.keys() == loaded_state.keys()
    for key in original_state:
        assert torch.equal(original_state[key], loaded_state[key]), key
    assert torch.isfinite(loaded.model.action_min).all()
    assert loaded.config == policy.config


def test_a_loaded_policy_with_its_saved_processors_plans_exactly_as_the_original(make_policy, tiny_dataset_stats, tmp_path):
    policy = make_policy()
    _save(policy, tiny_dataset_stats, tmp_path)
    loaded = CapePolicy.from_pretrained(tmp_path)
    preprocessor, postprocessor = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    original_pre, original_post = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    observation = task_in_workspace(tiny_dataset_stats, batch=2)
    actions = []
    for model, pre, post in ((policy, original_pre, original_post), (loaded, preprocessor, postprocessor)):
        torch.manual_seed(7)
        with torch.inference_mode():
            actions.append(post(model.select_action(pre(dict(observation)))))
    torch.testing.assert_close(actions[0], actions[1], rtol=0, atol=0)


def test_the_planner_of_a_checkpoint_is_overridable_as_lerobot_eval_does(make_policy, tiny_dataset_stats, tmp_path):
    _save(make_policy(planner="cape"), tiny_dataset_stats, tmp_path)
    # lerobot-eval --policy.path=<dir> --policy.planner=mpd goes through this call.
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--planner=mpd", "--delta=3"])
    assert (config.type, config.planner, config.delta) == ("cape", "mpd", 3)
    assert json.loads((tmp_path / "config.json").read_text())["planner"] == "cape"
    assert CapePolicy.from_pretrained(tmp_path, config=config)._planner.method == "mpd"


def test_the_model_card_names_the_planner_settings(make_policy):
    policy = make_policy(planner="cape", delta=2, m=2, guidance_scale=0.2, chi=5)
    card = str(policy.generate_model_card("local/cape_tiny", "cape", None, ["cape"]))
    assert "## CAPE planner settings" in card
    for line in ("| planner | `cape` |", "| intermediate noise level delta | 2 |", "| prefix length m | 2 |",
                 "| guidance scale lambda | 0.2 |", "| guidance space | `normalized` |",
                 "| guidance start step chi | 5 |",
                 "| collision sphere radius | 0.08 m |", "| safety margin | 0.06 m |"):
        assert line in card
    assert "local/cape_tiny" in card and "lerobot" in card


def test_the_model_card_says_which_guidance_convention_and_prior_check_are_active(make_policy):
    paper = str(make_policy().generate_model_card("local/cape_tiny", "cape", None, ["cape"]))
    assert "Guidance convention: normalized" in paper and "| prior-quality check | off" in paper
    extended = make_policy(guidance_space="metric", guidance_scale=0.05, collision_geometry="hand", prior_check=True)
    card = str(extended.generate_model_card("local/cape_tiny", "cape", None, ["cape"]))
    assert "Guidance convention: metric: each guided step moves a waypoint by -0.05 * grad_p L metres" in card
    assert "| collision geometry | `hand` |" in card
    assert "escalation: re-noise to delta 6, then fresh plans from noise, 4 candidates per rung" in card
