"""epsilon_theta: a 1-D temporal U-Net over the (N, d) trajectory, cross-attending to the task context."""

from __future__ import annotations

import copy
import math
import warnings

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sinusoidal embedding of the diffusion step t."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        frequencies = torch.exp(-math.log(10_000) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("frequencies", frequencies, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        angles = t.float().unsqueeze(-1) * self.frequencies
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(8, channels), channels)


class ResidualTemporalBlock(nn.Module):
    """Two temporal convolutions with the step embedding added in between, and a residual connection."""

    def __init__(self, in_channels: int, out_channels: int, step_dim: int, kernel_size: int):
        super().__init__()
        padding = kernel_size // 2
        self.conv_in = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=padding), _group_norm(out_channels), nn.Mish()
        )
        self.conv_out = nn.Sequential(
            nn.Conv1d(out_channels, out_channels, kernel_size, padding=padding),
            _group_norm(out_channels),
            nn.Mish(),
        )
        self.step_projection = nn.Linear(step_dim, out_channels)
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: Tensor, step_embedding: Tensor) -> Tensor:
        h = self.conv_in(x) + self.step_projection(step_embedding).unsqueeze(-1)
        return self.conv_out(h) + self.residual(x)


class ContextCrossAttention(nn.Module):
    """The waypoint features (queries) attend to the context tokens (keys and values); residual.

    Written with `scaled_dot_product_attention` rather than `nn.MultiheadAttention`, whose CPU path for
    distinct key/value widths costs about twice as much per call at these sizes.
    """

    def __init__(self, channels: int, context_dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(channels)
        self.to_query = nn.Linear(channels, channels)
        self.to_key_value = nn.Linear(context_dim, 2 * channels)
        self.to_out = nn.Linear(channels, channels)

    def keys_values(self, context_tokens: Tensor) -> tuple[Tensor, Tensor]:
        """The context's keys and values, (B, heads, H+2, channels / heads) each: they depend on neither
        the trajectory nor the step, so one denoising call computes them once (`TemporalUNet.condition`)."""
        batch, channels = context_tokens.shape[0], self.to_out.out_features
        key, value = self.to_key_value(context_tokens).chunk(2, dim=-1)
        return tuple(self._heads(tensor, batch, channels) for tensor in (key, value))

    def forward(self, x: Tensor, keys_values: tuple[Tensor, Tensor]) -> Tensor:
        batch, channels, length = x.shape
        query = self._heads(self.to_query(self.norm(x.transpose(1, 2))), batch, channels)
        attended = F.scaled_dot_product_attention(query, *keys_values)
        attended = self.to_out(attended.transpose(1, 2).reshape(batch, length, channels))
        return x + attended.transpose(1, 2)

    def _heads(self, tensor: Tensor, batch: int, channels: int) -> Tensor:
        return tensor.view(batch, -1, self.heads, channels // self.heads).transpose(1, 2)


class ContextEncoder(nn.Module):
    """Embeds O = (start, goal, H past states) as H + 2 tokens, each with a learned slot embedding."""

    def __init__(self, pose_dim: int, history_length: int, context_dim: int):
        super().__init__()
        self.pose_projection = nn.Sequential(
            nn.Linear(pose_dim, context_dim), nn.Mish(), nn.Linear(context_dim, context_dim)
        )
        self.slot_embedding = nn.Parameter(torch.randn(history_length + 2, context_dim) * 0.02)

    def forward(self, start: Tensor, goal: Tensor, history: Tensor) -> Tensor:
        poses = torch.cat([start.unsqueeze(1), goal.unsqueeze(1), history], dim=1)
        return self.pose_projection(poses) + self.slot_embedding


# One (key, value) pair per cross-attention layer, down, mid then up (`TemporalUNet.condition`).
ContextKeysValues = list[tuple[Tensor, Tensor]]


class TemporalUNet(nn.Module):
    """(tau_t (B, N, d), t (B,), context tokens (B, H+2, c)) -> predicted epsilon (B, N, d)."""

    def __init__(
        self,
        pose_dim: int,
        base_dim: int,
        dim_mults: tuple[int, ...],
        kernel_size: int,
        context_dim: int,
        heads: int,
        step_dim: int,
    ):
        super().__init__()
        dims = [base_dim * mult for mult in dim_mults]
        self.step_embedding = nn.Sequential(
            SinusoidalStepEmbedding(step_dim), nn.Linear(step_dim, step_dim * 2), nn.Mish(),
            nn.Linear(step_dim * 2, step_dim),
        )
        self.input_projection = nn.Conv1d(pose_dim, dims[0], kernel_size, padding=kernel_size // 2)

        self.down = nn.ModuleList()
        for level, dim in enumerate(dims):
            previous = dims[max(level - 1, 0)]
            is_last = level == len(dims) - 1
            self.down.append(
                nn.ModuleList([
                    ResidualTemporalBlock(previous, dim, step_dim, kernel_size),
                    ContextCrossAttention(dim, context_dim, heads),
                    nn.Identity() if is_last else nn.Conv1d(dim, dim, 3, stride=2, padding=1),
                ])
            )
        self.mid_block = ResidualTemporalBlock(dims[-1], dims[-1], step_dim, kernel_size)
        self.mid_attention = ContextCrossAttention(dims[-1], context_dim, heads)

        self.up = nn.ModuleList()
        for level in range(len(dims) - 1, 0, -1):
            self.up.append(
                nn.ModuleList([
                    ResidualTemporalBlock(dims[level] * 2, dims[level - 1], step_dim, kernel_size),
                    ContextCrossAttention(dims[level - 1], context_dim, heads),
                    nn.ConvTranspose1d(dims[level - 1], dims[level - 1], 4, stride=2, padding=1),
                ])
            )
        self.output = nn.Sequential(
            ResidualTemporalBlock(dims[0] * 2, dims[0], step_dim, kernel_size),
            nn.Conv1d(dims[0], pose_dim, 1),
        )

    def forward(self, tau: Tensor, t: Tensor, context: Tensor | ContextKeysValues) -> Tensor:
        """`context`: the context tokens (B, H+2, c), or their keys and values from `condition`, which one
        denoising call computes once for all its steps (they depend on neither tau_t nor t)."""
        keys_values = self.condition(context) if isinstance(context, Tensor) else context
        step = self.step_embedding(t)
        x = self.input_projection(tau.transpose(1, 2))
        layers = iter(keys_values)
        skips = []
        for block, attention, downsample in self.down:
            x = attention(block(x, step), next(layers))
            skips.append(x)
            x = downsample(x)
        x = self.mid_attention(self.mid_block(x, step), next(layers))
        for block, attention, upsample in self.up:
            x = attention(block(torch.cat([x, skips.pop()], dim=1), step), next(layers))
            x = upsample(x)
        final_block, projection = self.output
        x = projection(final_block(torch.cat([x, skips.pop()], dim=1), step))
        return x.transpose(1, 2)

    def condition(self, context_tokens: Tensor) -> ContextKeysValues:
        """Every cross-attention's keys and values of the context tokens, in the order `forward` uses them."""
        attentions = [attention for _, attention, _ in self.down]
        attentions += [self.mid_attention] + [attention for _, attention, _ in self.up]
        return [attention.keys_values(context_tokens) for attention in attentions]


class TracedUNet:
    """A `TemporalUNet`'s inference passes run as a TorchScript trace of it, made on first use.

    Bit for bit the eager network's outputs (the trace replays the same ATen kernels; no fusion on the CPU),
    for any batch size, and it shares the network's parameters, so in-place updates (training, loading
    weights) reach it. What it saves is Python's per-module overhead, which at batch 1 is most of a pass of
    this small network (`examples/refinement_ab.py`). A trace rather than `torch.compile`, whose inductor
    took over a minute to compile each batch size on a 2-core CPU and does not promise the eager float
    results, or `torch.export`, whose module ran no faster than eager (docs/configuration.md). A trace is
    kept per parameter placement (device, dtype, storage), so moving the network traces it again. Not copied with the policy
    (a deep copy or pickle starts with no trace). A network with forward hooks on it or its layers runs
    eagerly, so that the hooks see every pass.
    """

    def __init__(self, unet: TemporalUNet):
        self.unet = unet
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}

    def __call__(self, tau: Tensor, t: Tensor, keys_values: ContextKeysValues) -> Tensor:
        if self._hooked():
            return self.unet(tau, t, keys_values)  # a trace would run past the hooks
        parameter = next(self.unet.parameters())
        key = (parameter.device, parameter.dtype, parameter.data_ptr(), tau.dtype, len(keys_values))
        if key not in self._traces:
            self._traces.clear()  # the network moved: the old traces point at its old placement
            self._traces[key] = self._trace(tau, t, keys_values)
        return self._traces[key](tau, t, keys_values)

    def _hooked(self) -> bool:
        """Whether a forward hook watches the network or one of its layers (a user's, or a test's counter)."""
        if nn.modules.module._global_forward_hooks or nn.modules.module._global_forward_pre_hooks:
            return True
        return any(module._forward_hooks or module._forward_pre_hooks for module in self.unet.modules())

    def _trace(self, tau: Tensor, t: Tensor, keys_values: ContextKeysValues) -> torch.jit.ScriptModule:
        # Example inputs of batch 2 made outside inference mode (a trace cannot keep inference tensors);
        # batch 2 rather than 1, so that nothing in the trace can specialise on a batch of one.
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            # The deprecation notice, and GroupNorm's "more than 1 value per channel" size check read
            # as a Python bool, which only guards training-mode batch statistics.
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            example = (
                torch.zeros(2, *tau.shape[1:], device=tau.device, dtype=tau.dtype),
                torch.ones(2, device=t.device, dtype=t.dtype),
                [tuple(torch.zeros(2, *x.shape[1:], device=x.device, dtype=x.dtype) for x in pair)
                 for pair in keys_values],
            )
            return torch.jit.trace(self.unet, example, check_trace=False)

    def __getstate__(self) -> dict:
        return {"unet": self.unet, "_traces": {}}

    def __deepcopy__(self, memo: dict) -> TracedUNet:
        return TracedUNet(copy.deepcopy(self.unet, memo))
