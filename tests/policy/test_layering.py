"""The policy loads without a simulator: MuJoCo and mink come in only when the arm's links are used.

Each check runs in a fresh interpreter, since this test process has imported MuJoCo already.
"""

import subprocess
import sys

SIMULATOR = ("mujoco", "mink")


def _run(code: str) -> str:
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1]


def _loaded(names=SIMULATOR) -> str:
    return f"print(sorted(n for n in {names!r} if n in sys.modules))"


def test_importing_the_config_loads_no_simulator():
    assert _run(f"import sys\nimport lerobot_cape.policy.configuration_cape\n{_loaded()}") == "[]"


def test_a_saved_config_loads_and_the_policy_imports_without_a_simulator(tmp_path):
    # A checkpoint's config with every beyond-the-paper geometry on, read back as LeRobot reads it; then
    # the policy's modules. Building the arm's link model (what arm_links does at the first guided step)
    # is what brings MuJoCo in, and the last line shows this check sees it.
    code = f"""
import sys
from lerobot.configs.policies import PreTrainedConfig
from lerobot_cape.policy.configuration_cape import CapeConfig

CapeConfig(arm_links=True, collision_geometry="hand_wrist", device="cpu").save_pretrained({str(tmp_path)!r})
config = PreTrainedConfig.from_pretrained({str(tmp_path)!r})
assert type(config) is CapeConfig and config.arm_links and config.collision_geometry == "hand_wrist"
import lerobot_cape.policy.modeling_cape, lerobot_cape.policy.processor_cape
{_loaded()}
from lerobot_cape.policy.collision_cost import ArmLinkSpheres
assert len(ArmLinkSpheres().radii) > 0
{_loaded(("mujoco",))}
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    before, after = result.stdout.strip().splitlines()[-2:]
    assert before == "[]"
    assert after == "['mujoco']"


def test_another_arm_plugs_in_through_the_arm_model_interface():
    # A user's arm (here one sphere 0.1 m below the TCP) given to the link cost as an `ArmModel`: its
    # prediction is used, moved by its maps for a plan within the trust radius, and MuJoCo stays out.
    code = f"""
import sys
import numpy as np
import torch
from lerobot_cape.policy.collision_cost import ArmLinkSpheres
from lerobot_cape.policy.diffusion import PointCloud
from lerobot_cape.robot.arm_model import ArmPath

class OneSphereArm:
    radii = np.array([0.05])
    calls = 0

    def predict(self, joints, poses):
        OneSphereArm.calls += 1
        centres = poses[:, None, :3] - np.array([0.0, 0.0, 0.1])
        return ArmPath(centres, np.broadcast_to(np.eye(3), (len(poses), 1, 3, 3)).copy(), np.tile(joints, (len(poses), 1)))

links = ArmLinkSpheres(waypoints=4, trust_radius=0.03, arm=OneSphereArm())
cloud = PointCloud(torch.zeros(1, 1, 3), torch.ones(1, 1, dtype=torch.bool), arm_joints=torch.zeros(1, 7))
poses = torch.zeros(1, 6, 9)
poses[0, :, 0] = torch.linspace(0.3, 0.8, 6)
first = links.centres(poses, cloud)
assert first.shape == (1, 4, 1, 3) and OneSphereArm.calls == 1
assert torch.allclose(first[0, :, 0], poses[0, :4, :3] - torch.tensor([0.0, 0.0, 0.1]))
moved = poses.clone()
moved[0, 2, 1] += 0.01
second = links.centres(moved, cloud)
assert OneSphereArm.calls == 1, "a move within the trust radius must reuse the prediction"
assert torch.allclose(second[0, 2, 0] - first[0, 2, 0], torch.tensor([0.0, 0.01, 0.0]))
moved[0, 3, 1] += 0.05
links.centres(moved, cloud)
assert OneSphereArm.calls == 2, "a move beyond the trust radius must predict again"
{_loaded()}
"""
    assert _run(code) == "[]"
