"""Feature keys and shared sizes: the contract between the environment, the dataset and the policy."""

from lerobot.utils.constants import ACTION, OBS_STATE

# 9-D end-effector pose: position (3, metres, world frame) + 6-D rotation (first two columns of R).
POSE_DIM = 9
OBS_GOAL = "observation.goal"
OBS_POINT_CLOUD = "observation.point_cloud"
# 1 for a real point, 0 for padding; a cloud whose mask is all zero is empty (no guidance).
OBS_POINT_CLOUD_MASK = "observation.point_cloud_mask"
# The arm's 7 joint angles (rad): not a network input; full-body guidance (`arm_links`) reads them to
# place the links along a plan.
OBS_JOINTS = "observation.joint_positions"
# (B, P, 3) m/s of each cloud row as the camera pipeline estimates it (`lerobot_cape.perception.part_motion`),
# zero where none is seen; read by a policy with `obstacle_motion = "observed"`.
OBS_POINT_CLOUD_VELOCITY = "observation.point_cloud_velocity"

# Raw keys the Gymnasium environment returns, before LeRobot's preprocess_observation.
ENV_STATE = "agent_pos"
ENV_GOAL = "goal"
ENV_POINT_CLOUD = "point_cloud"
ENV_POINT_CLOUD_MASK = "point_cloud_mask"
ENV_JOINTS = "joint_positions"
ENV_POINT_CLOUD_VELOCITY = "point_cloud_velocity"

TASK_DESCRIPTION = "Move the end-effector to the target object without touching any obstacle."

__all__ = [
    "ACTION",
    "OBS_STATE",
    "POSE_DIM",
    "OBS_GOAL",
    "OBS_POINT_CLOUD",
    "OBS_POINT_CLOUD_MASK",
    "OBS_JOINTS",
    "OBS_POINT_CLOUD_VELOCITY",
    "ENV_STATE",
    "ENV_GOAL",
    "ENV_POINT_CLOUD",
    "ENV_POINT_CLOUD_MASK",
    "ENV_JOINTS",
    "ENV_POINT_CLOUD_VELOCITY",
    "TASK_DESCRIPTION",
]
