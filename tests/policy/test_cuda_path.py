"""The full-body, checked CAPE on a GPU: the cost, the check, the escalation and the arm predictor's results
follow the policy's device (the predictor itself runs MuJoCo on the CPU; its results are moved once)."""

import numpy as np
import pytest
import torch

from lerobot_cape.constants import OBS_JOINTS
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors
from lerobot_cape.robot.panda_model import HOME_QPOS

from .helpers import task_in_workspace

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_select_action_and_the_chunk_plan_on_cuda_with_the_links_the_check_and_best_of_k(make_policy,
                                                                                           tiny_dataset_stats):
    policy = make_policy(collision_geometry="hand_wrist", arm_links=True, plan_candidates=2, prior_check=True,
                         guidance_space="metric", guidance_scale=0.05, device="cuda").to("cuda")
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    # An obstacle between start and goal: the untrained network's plans run through it, so the check fires
    # and the ladder's rungs (re-noised and fresh candidates) run too.
    observation = {**task_in_workspace(tiny_dataset_stats, batch=2),
                   OBS_JOINTS: np.tile(HOME_QPOS.astype(np.float32), (2, 1))}
    with torch.inference_mode():
        for _ in range(2 * policy.config.m + 1):  # the first plan, then two refinements
            action = policy.select_action(preprocessor(dict(observation)))
            assert action.device.type == "cuda" and action.shape == (2, 9) and torch.isfinite(action).all()
        assert policy.planned_trajectory().device.type == "cuda"
        assert len(policy.first_plan_wall_times) == 1 and len(policy.refinement_wall_times) == 2
        chunk = policy.predict_action_chunk(preprocessor(dict(observation)), inference_delay=1,
                                            prev_chunk_left_over=policy._planner.tau_0[:, 2:])
    assert chunk.device.type == "cuda" and torch.isfinite(chunk).all()
