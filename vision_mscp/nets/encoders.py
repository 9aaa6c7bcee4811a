"""Observation encoders: the IMPALA CNN for frames and an MLP for state vectors.

Frames arrive as uint8 (B, H, W, C); :func:`frames_to_input` turns them into float (B, C, H, W)
in [0, 1], in ``torch.channels_last`` memory layout when asked (faster for these CNNs on CPU;
docs/benchmarks.md, "Pretraining throughput"). The layout never changes the numbers a network computes,
only the speed, so checkpoints move freely between layouts.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

#: Named IMPALA variants. "impala" is the reference network (docs/algorithm.md: stacks of 16, 32, 32
#: channels, two residual blocks a stack). "impala_small" keeps the channels and uses one residual
#: block a stack (OGBench's ``impala_small``), for CPU runs.
IMPALA_VARIANTS: dict[str, dict] = {
    "impala": {"channels": (16, 32, 32), "num_blocks": 2},
    "impala_small": {"channels": (16, 32, 32), "num_blocks": 1},
}


def init_weights(module: nn.Module) -> nn.Module:
    """Xavier-uniform weights and zero biases for every Linear and Conv2d (the JAX references' init)."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    return module


def frames_to_input(frames: torch.Tensor, channels_last: bool = True) -> torch.Tensor:
    """uint8 (B, H, W, C) frames -> float32 (B, C, H, W) in [0, 1].

    Permuting an NHWC tensor already gives channels_last strides, so with ``channels_last`` the
    conversion is a single elementwise pass; otherwise the result is made NCHW-contiguous.
    """
    if frames.ndim != 4:
        raise ValueError(f"expected frames of shape (B, H, W, C), got {tuple(frames.shape)}")
    x = frames.permute(0, 3, 1, 2)
    if frames.dtype == torch.uint8:
        x = x.float().div_(255.0)
    else:
        x = x.float()
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    return x.contiguous(memory_format=fmt)


def central_crop_origin(height: int, width: int, crop: int) -> tuple[int, int]:
    """(top, left) of the central ``crop`` x ``crop`` window of a ``height`` x ``width`` image, where
    ``network.frame_crop`` cuts (:class:`ImpalaCNN`; pretraining's check of what the crop hides uses the same)."""
    return (height - crop) // 2, (width - crop) // 2


class ResidualBlock(nn.Module):
    """relu -> conv3x3 -> relu -> conv3x3, plus the skip connection."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv0(F.relu(x))
        y = self.conv1(F.relu(y))
        return x + y


class ImpalaStack(nn.Module):
    """conv3x3 stride 1 -> maxpool 3x3 stride 2 -> ``num_blocks`` residual blocks."""

    def __init__(self, in_channels: int, out_channels: int, num_blocks: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        # TF "SAME" pooling pads (0, 1) on even sizes; PyTorch's symmetric padding=1 gives the
        # same output size (ceil(n / 2)) with windows shifted by one pixel. That shift does not
        # matter for learning and avoids an extra padding copy per stack.
        self.pool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.blocks = nn.Sequential(*[ResidualBlock(out_channels) for _ in range(num_blocks)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.pool(self.conv(x)))


class ImpalaCNN(nn.Module):
    """The IMPALA CNN (Espeholt et al., 2018) as used by HIQL and MSCP on Procgen maze.

    Input: float (B, C, H, W) in [0, 1]. Output: the flattened features after a final relu,
    ``out_dim`` = channels[-1] * ceil(H / 8) * ceil(W / 8) (2048 for 64x64 with 32 channels).
    Two CPU-run options, not the references' network, each cutting the convolutions' cost:
    ``input_crop`` c > 0 first keeps the central c x c pixels (for scenes whose border never
    changes, such as small mazes in a larger world), then ``input_pool`` k > 1 averages k x k
    pixel blocks (H and W become H // k, W // k).
    """

    def __init__(
        self,
        in_channels: int = 3,
        image_size: tuple[int, int] = (64, 64),
        channels: Sequence[int] = (16, 32, 32),
        num_blocks: int = 2,
        input_pool: int = 1,
        input_crop: int = 0,
    ):
        super().__init__()
        if not 0 <= input_crop <= min(image_size):
            raise ValueError(f"input_crop must be in [0, {min(image_size)}] for {image_size} images, got {input_crop}")
        self.input_crop = int(input_crop)
        self.image_size = (input_crop, input_crop) if input_crop else tuple(image_size)
        if input_pool < 1 or input_pool > min(self.image_size):
            raise ValueError(f"input_pool must be in [1, {min(self.image_size)}] for {self.image_size} images, "
                             f"got {input_pool}")
        self.input_pool = int(input_pool)
        stacks, c, (h, w) = [], in_channels, (self.image_size[0] // input_pool, self.image_size[1] // input_pool)
        for out_c in channels:
            stacks.append(ImpalaStack(c, out_c, num_blocks))
            c, h, w = out_c, (h + 1) // 2, (w + 1) // 2
        self.stacks = nn.Sequential(*stacks)
        self.in_channels = in_channels
        self.out_dim = c * h * w
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_crop:
            top, left = central_crop_origin(x.shape[-2], x.shape[-1], self.input_crop)
            x = x[..., top : top + self.input_crop, left : left + self.input_crop]
        if self.input_pool > 1:
            x = F.avg_pool2d(x, self.input_pool)
        x = F.relu(self.stacks(x))
        # flatten in logical (C, H, W) order whatever the memory layout, so that weights after
        # the CNN mean the same thing in both layouts
        return x.flatten(1)


def mlp_layers(in_dim: int, hidden_dims: Sequence[int], layer_norm: bool,
               batch_norm: bool = False) -> tuple[list[nn.Module], int]:
    """Linear (-> BatchNorm) -> GELU (-> LayerNorm) for each hidden size; returns the layers and the output width."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden_dims:
        layers += [nn.Linear(d, h), *([nn.BatchNorm1d(h)] if batch_norm else []), nn.GELU()]
        if layer_norm:
            layers.append(nn.LayerNorm(h))
        d = h
    return layers, d


class StateFeatures(nn.Module):
    """The input of ``num_inputs`` state vectors concatenated (``num_inputs * obs_dim`` wide), keeping the
    first ``keep_dims`` entries of each (its positions, dropping the velocities; 0 keeps all of it, the
    identity). Not in the paper, which has no state inputs to choose from."""

    def __init__(self, obs_dim: int, num_inputs: int = 1, keep_dims: int = 0):
        super().__init__()
        if not 0 <= keep_dims <= obs_dim:
            raise ValueError(f"keep_dims must be in 0..{obs_dim} (the state's size), got {keep_dims}")
        self.obs_dim, self.num_inputs = obs_dim, num_inputs
        self.keep_dims = keep_dims or obs_dim
        self.out_dim = num_inputs * self.keep_dims

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.keep_dims == self.obs_dim:
            return x
        return x.unflatten(-1, (self.num_inputs, self.obs_dim))[..., : self.keep_dims].flatten(-2)


class MLPEncoder(nn.Module):
    """An encoder for state vectors: :class:`StateFeatures`, then Linear -> GELU -> LayerNorm per hidden size
    (with ``batch_norm``, Linear -> BatchNorm -> GELU -> LayerNorm).

    With no hidden sizes and every entry kept it is the identity (``out_dim`` = ``in_dim``), which is what
    the state-based references do for the value's state input and the planners.
    """

    def __init__(self, in_dim: int, hidden_dims: Sequence[int] = (512, 512), layer_norm: bool = True,
                 features: StateFeatures | None = None, batch_norm: bool = False):
        super().__init__()
        self.features = features if features is not None else StateFeatures(in_dim)
        layers, self.out_dim = mlp_layers(self.features.out_dim, hidden_dims, layer_norm, batch_norm)
        self.net = nn.Sequential(*layers)
        self.in_dim = in_dim
        init_weights(self.net)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.features(x))


class MotionCNN(nn.Module):
    """Features of a frame difference s_{t+1} - s_t that do not depend on where in the frame something moved:
    three 3x3 convolutions (the last two of stride 2), then the global max and mean of each channel.

    The inverse-dynamics model of ``online.passive_actions`` reads the difference with it. Through a flatten (as the
    IMPALA CNN's), a model learns each position and maze apart and names the moves it saw online far better than
    the recordings'. The static scene cancels in the difference, and pooled over positions, a move learned in one
    place is recognised in every other.
    """

    def __init__(self, in_channels: int, channels: Sequence[int] = (16, 32, 32)):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, c in enumerate(channels):
            layers += [nn.Conv2d(c_in, c, 3, stride=1 if i == 0 else 2, padding=1), nn.ReLU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.out_dim = 2 * c_in
        init_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.convs(x)
        return torch.cat([h.amax(dim=(2, 3)), h.mean(dim=(2, 3))], dim=1)


class ProjectedEncoder(nn.Module):
    """A trunk (CNN) followed by Linear -> GELU -> LayerNorm to ``proj_dim`` features.

    The references put a 512-wide dense layer after the IMPALA flatten for every encoder except
    the goal representation (which maps the flatten straight to the latent). With ``batch_norm`` (not in the
    references) the dense layer's pre-activations are standardised over the batch first, Linear -> BatchNorm ->
    GELU -> LayerNorm, so no input-independent pattern of the trunk's can outweigh what varies between inputs.
    """

    def __init__(self, trunk: nn.Module, proj_dim: int, batch_norm: bool = False):
        super().__init__()
        self.trunk = trunk
        norm = [nn.BatchNorm1d(proj_dim)] if batch_norm else []
        self.proj = nn.Sequential(nn.Linear(trunk.out_dim, proj_dim), *norm, nn.GELU(), nn.LayerNorm(proj_dim))
        self.out_dim = proj_dim
        init_weights(self.proj)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.trunk(x))


def make_encoder(
    obs_shape: Sequence[int],
    *,
    num_inputs: int = 1,
    pixel_encoder: str = "impala",
    proj_dim: int = 512,
    mlp_dims: Sequence[int] = (),
    input_pool: int = 1,
    input_crop: int = 0,
    state_keep_dims: int = 0,
    batch_norm: bool = False,
) -> nn.Module:
    """Build one role's encoder for ``num_inputs`` observations concatenated on the last axis.

    Args:
        obs_shape: (H, W, C) for frames or (D,) for state vectors (one observation).
        num_inputs: 1 for enc(s), 2 for the concatenation [g ; s] (6 channels on RGB frames).
        pixel_encoder: a key of :data:`IMPALA_VARIANTS` (frames only).
        proj_dim: width of the dense layer after the CNN; 0 keeps the raw flatten (frames only).
        mlp_dims: hidden sizes of the MLP encoder (state vectors only; empty = identity).
        input_pool: average-pool frames by this factor before the CNN (frames only; 1 = none).
        input_crop: keep the central c x c pixels before the CNN (frames only; 0 = whole frame).
        state_keep_dims: state vectors only, the entries of each kept (:class:`StateFeatures`; 0 = all).
        batch_norm: BatchNorm before each dense layer's GELU (:class:`ProjectedEncoder`, :class:`MLPEncoder`;
            ``network.scp_batch_norm``); nothing where the encoder has no dense layer.

    The result has an ``out_dim`` attribute.
    """
    if len(obs_shape) == 3:
        if pixel_encoder not in IMPALA_VARIANTS:
            raise ValueError(f"unknown pixel encoder {pixel_encoder!r}; choose one of {sorted(IMPALA_VARIANTS)}")
        h, w, c = obs_shape
        trunk = ImpalaCNN(c * num_inputs, (h, w), **IMPALA_VARIANTS[pixel_encoder], input_pool=input_pool,
                         input_crop=input_crop)
        return ProjectedEncoder(trunk, proj_dim, batch_norm) if proj_dim > 0 else trunk
    if len(obs_shape) == 1:
        features = StateFeatures(obs_shape[0], num_inputs, state_keep_dims)
        return MLPEncoder(obs_shape[0] * num_inputs, mlp_dims, features=features, batch_norm=batch_norm)
    raise ValueError(f"observations must be (H, W, C) frames or (D,) vectors, got shape {tuple(obs_shape)}")
