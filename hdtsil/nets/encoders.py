"""Observation encoders, selected by name: none, MLP (vectors), CNN (image frames).

Every encoder maps a flat batch ``(N, *obs_shape)`` to features ``(N, out_dim)``, which the
policy concatenates with its recurrent state and attention readout before its heads (Appendix
B.2); the flat Apple-Gold policy uses ``"none"`` and sees only embeddings. The CNN's torsos and
its bfloat16 mode: docs/interfaces.md, "GRU backends and CNN torsos".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from hdtsil.nets.config import CNN_DTYPES, NetConfig
from hdtsil.runtime import native_bfloat16


class ObsEncoder(nn.Module):
    """Base class: ``out_dim`` features per observation."""

    out_dim: int = 0
    obs_shape: tuple[int, ...] | None = None


class NoEncoder(ObsEncoder):
    """No observation features (``out_dim == 0``); observations may be ``None``."""

    def __init__(self) -> None:
        super().__init__()
        self.out_dim = 0

    def forward(self, obs: Tensor) -> Tensor:  # pragma: no cover - never called by the policy
        return obs.new_zeros((obs.shape[0], 0))


class MLPEncoder(ObsEncoder):
    """Flattened observation through tanh fully-connected layers ``units``."""

    def __init__(self, obs_shape: Sequence[int], units: Sequence[int]) -> None:
        super().__init__()
        self.obs_shape = tuple(int(s) for s in obs_shape)
        layers: list[nn.Module] = []
        last = math.prod(self.obs_shape)
        for u in units:
            layers += [nn.Linear(last, u), nn.Tanh()]
            last = u
        self.net = nn.Sequential(*layers)
        self.out_dim = last

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs.reshape(obs.shape[0], -1).float())


ConvSpec = tuple[int, int, int, int]
"""One convolution: (out channels, kernel, stride, padding)."""

CNN_TORSOS: dict[str, tuple[ConvSpec, ...]] = {
    "nature": ((32, 8, 4, 0), (64, 4, 2, 0), (64, 3, 1, 0)),
    "small": ((32, 3, 1, 1), (64, 3, 2, 0), (64, 3, 1, 0)),
}
"""The CNN encoder's torsos, largest frames first: ``"nature"`` (Nature DQN, for 84x84 Atari
frames; frames of at least 36x36) and ``"small"`` (map-sized images such as Apple-Gold's 13x17
RGB map; at least 7x7)."""


def _conv_out(size: int, convs: Sequence[ConvSpec]) -> int:
    """Side of the torso's output for an input side ``size`` (<= 0: the frame is too small)."""
    for _, k, stride, pad in convs:
        if size + 2 * pad < k:
            return 0
        size = (size + 2 * pad - k) // stride + 1
    return size


def min_frame_size(torso: str) -> int:
    """The smallest frame side the torso accepts (36 for "nature", 7 for "small")."""
    size = 1
    while _conv_out(size, CNN_TORSOS[torso]) < 1:
        size += 1
    return size


def select_torso(height: int, width: int, torso: str = "auto") -> str:
    """The torso for (height, width) frames: ``torso`` itself when named (it must fit), or
    with ``"auto"`` the first of :data:`CNN_TORSOS` that fits. ValueError naming the sizes
    when the frame is too small."""
    if torso != "auto" and torso not in CNN_TORSOS:
        raise ValueError(f"cnn torso {torso!r} is not one of {('auto', *CNN_TORSOS)}")
    names = list(CNN_TORSOS) if torso == "auto" else [torso]
    for name in names:
        if min(height, width) >= min_frame_size(name):
            return name
    need = ", ".join(f"{n} >= {min_frame_size(n)}x{min_frame_size(n)}" for n in names)
    raise ValueError(
        f"cnn encoder: a {height}x{width} frame is too small for the {' or '.join(names)} "
        f"torso ({need})"
    )


class CNNEncoder(ObsEncoder):
    """Three ReLU convolutions (a torso of :data:`CNN_TORSOS`), then FC ``units`` (ReLU).

    Takes ``(C, H, W)`` or ``(H, W, C)`` frames (channels-last when the last dimension is the
    smallest, e.g. 84x84x4 or Apple-Gold's 13x17x3); uint8 frames are scaled by 1/255.
    ``torso``: "nature", "small" or "auto" (the Nature torso when the frame fits it, 36x36
    and up, else the small one, 7x7 and up); the chosen one is ``self.torso``. ``dtype``:
    "float32", "bfloat16" or "auto" (the layers' arithmetic; :meth:`set_dtype` changes it).
    """

    def __init__(
        self,
        obs_shape: Sequence[int],
        units: int = 512,
        torso: str = "auto",
        dtype: str = "float32",
    ) -> None:
        super().__init__()
        self.set_dtype(dtype)
        self.obs_shape = tuple(int(s) for s in obs_shape)
        if len(self.obs_shape) != 3:
            raise ValueError(f"cnn encoder needs (C, H, W) or (H, W, C) frames, got {obs_shape}")
        self.channels_last = self.obs_shape[-1] < self.obs_shape[0]
        c, h, w = (
            (self.obs_shape[2], self.obs_shape[0], self.obs_shape[1])
            if self.channels_last
            else self.obs_shape
        )
        self.torso = select_torso(h, w, torso)
        layers: list[nn.Module] = []
        last = c
        for out, k, stride, pad in CNN_TORSOS[self.torso]:
            layers += [nn.Conv2d(last, out, k, stride=stride, padding=pad), nn.ReLU()]
            last = out
        self.convs = nn.Sequential(*layers, nn.Flatten())
        flat = last * _conv_out(h, CNN_TORSOS[self.torso]) * _conv_out(w, CNN_TORSOS[self.torso])
        self.fc = nn.Sequential(nn.Linear(flat, units), nn.ReLU())
        self.out_dim = units

    def set_dtype(self, dtype: str) -> None:
        """The layers' arithmetic from now on: "float32", "bfloat16" or "auto" (bfloat16 where
        the CPU has bfloat16 instructions, :func:`hdtsil.runtime.native_bfloat16`, else
        float32; ``compute_dtype`` says which). Not part of the parameters, so a checkpoint
        loads into either."""
        if dtype not in CNN_DTYPES:
            raise ValueError(f"cnn encoder dtype {dtype!r} is not one of {CNN_DTYPES}")
        if dtype == "auto":
            dtype = "bfloat16" if native_bfloat16() else "float32"
        self.compute_dtype = dtype

    def forward(self, obs: Tensor) -> Tensor:
        if self.compute_dtype == "bfloat16":
            with torch.autocast(obs.device.type, dtype=torch.bfloat16):
                return self._features(obs).float()
        return self._features(obs)

    def _features(self, obs: Tensor) -> Tensor:
        x = obs.float() / 255.0 if obs.dtype == torch.uint8 else obs.float()
        if self.channels_last:
            x = x.permute(0, 3, 1, 2)
        # Convolutions on channels-last input run forward and backward 1.41x faster on the
        # CPU (84x84x4 frames, batch 256, one thread: bench/results/cnn_encoder.json).
        x = x.contiguous(memory_format=torch.channels_last)
        return self.fc(self.convs(x))


class NatureCNN(CNNEncoder):
    """:class:`CNNEncoder` with the Nature-DQN torso: conv 32x8x8/4, 64x4x4/2, 64x3x3/1."""

    def __init__(self, obs_shape: Sequence[int], units: int = 512) -> None:
        super().__init__(obs_shape, units, torso="nature")


def make_encoder(
    name: str, obs_shape: Sequence[int] | None, config: NetConfig | None = None
) -> ObsEncoder:
    """The encoder called ``name`` ("none", "mlp", "cnn") for observations of ``obs_shape``."""
    config = config or NetConfig()
    if name == "none":
        return NoEncoder()
    if obs_shape is None:
        raise ValueError(f"encoder {name!r} needs an observation shape, got None")
    if name == "mlp":
        return MLPEncoder(obs_shape, config.mlp_units)
    if name == "cnn":
        return CNNEncoder(obs_shape, config.cnn_units, config.cnn_torso, config.cnn_dtype)
    raise ValueError(f"unknown encoder {name!r}; expected one of 'none', 'mlp', 'cnn'")
