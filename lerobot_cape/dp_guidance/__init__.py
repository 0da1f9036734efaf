"""Policy type `cape_dp_guidance`: LeRobot's own Diffusion Policy checkpoint, sampled with CAPE's collision guidance.

The paper's DP+Guidance baseline (an inference-time guided variant of Diffusion Policy, Chi et al.). The
network is trained by `lerobot-train --policy.type=diffusion`, unchanged; this package only adds the guidance
step inside the denoising loop, the point cloud it needs, and the goal's mapping onto the diffusion policy's
`observation.environment_state` input.
"""
