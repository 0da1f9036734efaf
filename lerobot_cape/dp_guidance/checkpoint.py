"""A `cape_dp_guidance` checkpoint from a `diffusion` one, for `lerobot-eval --policy.path=...`.

    python -m lerobot_cape.dp_guidance.checkpoint --dp-checkpoint outputs/dp/checkpoints/last/pretrained_model \
        --output outputs/dp_guidance
    lerobot-eval --policy.path=outputs/dp_guidance --policy.guidance_space=metric --policy.guidance_scale=0.05 \
        --env.type=panda_clutter ...

`lerobot-eval` builds the policy class named by config.json's `type`, so the guided policy needs a folder of
its own: the same weights, the diffusion config with the guidance fields, and processors that rename the
environment's goal and carry the point cloud (`processor_cape_dp_guidance`), with the checkpoint's statistics.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline

from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig
from lerobot_cape.dp_guidance.modeling_cape_dp_guidance import CapeDPGuidancePolicy
from lerobot_cape.dp_guidance.processor_cape_dp_guidance import make_cape_dp_guidance_pre_post_processors

PREPROCESSOR_FILE = "policy_preprocessor.json"


def write_guided_checkpoint(dp_checkpoint: str | Path, output: str | Path, **guidance) -> Path:
    """Writes `output` (a `cape_dp_guidance` checkpoint) from the `diffusion` checkpoint `dp_checkpoint`."""
    config = CapeDPGuidanceConfig.from_diffusion_checkpoint(dp_checkpoint, **guidance)
    policy = CapeDPGuidancePolicy.from_pretrained(dp_checkpoint, config=config)
    output = Path(output)
    policy.save_pretrained(output)
    preprocessor = PolicyProcessorPipeline.from_pretrained(dp_checkpoint, config_filename=PREPROCESSOR_FILE)
    (normalizer,) = [s for s in preprocessor.steps if isinstance(s, NormalizerProcessorStep)]
    for pipeline in make_cape_dp_guidance_pre_post_processors(config, dataset_stats=normalizer.stats):
        pipeline.save_pretrained(output)
    return output


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--dp-checkpoint", type=Path, required=True, help="a lerobot-train --policy.type=diffusion checkpoint"
    )
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    print(f"cape_dp_guidance checkpoint in {write_guided_checkpoint(args.dp_checkpoint, args.output)}")


if __name__ == "__main__":
    main()
