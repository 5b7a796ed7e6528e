"""Architecture configuration of the trajectory-conditioned policy (Appendix B.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

ENCODERS = ("none", "mlp", "cnn")
DEMO_ENCODERS = ("gru", "fc")
GRU_BACKENDS = ("packed", "torch")
CNN_TORSOS = ("auto", "nature", "small")
CNN_DTYPES = ("float32", "bfloat16", "auto")


@dataclass(frozen=True)
class NetConfig:
    """Sizes and switches of :class:`hdtsil.nets.TrajectoryPolicy`; defaults follow B.2."""

    encoder: Literal["none", "mlp", "cnn"] = "none"
    """Observation encoder: none (flat Apple-Gold), mlp (vectors) or cnn (image frames)."""
    embed_units: int = 64
    """Units of the fully-connected layer (ReLU) applied to every state embedding."""
    hidden_size: int = 128
    """GRU hidden size H."""
    attention_units: int = 128
    """Width of the additive (Bahdanau) attention's projections."""
    use_demo: bool = True
    """Attend over the demonstration part; False gives the plain recurrent PPO network."""
    demo_encoder: Literal["gru", "fc"] = "gru"
    """gru: demo states' FC features run through the shared GRU (from zero); fc: used as is."""
    demo_offset_scale: float = 0.0
    """0: the demo states enter as they are (B.2). A positive value: each demo state enters
    as its offset from the agent's own embedding at that step (network view, every input
    dimension), times this factor, through its own FC layer (``demo_embed``); the demo is
    then encoded afresh at every step (no sharing of part encodings)."""
    mlp_units: tuple[int, ...] = (64, 64)
    """Hidden layers (tanh) of the MLP observation encoder; the last is its output size."""
    cnn_units: int = 512
    """Output units of the CNN encoder's fully-connected layer after the three convolutions."""
    cnn_torso: Literal["auto", "nature", "small"] = "auto"
    """CNN convolutions: nature (frames >= 36x36), small (>= 7x7), auto: nature if it fits."""
    cnn_dtype: Literal["float32", "bfloat16", "auto"] = "float32"
    """Arithmetic of the CNN encoder's layers: float32, or bfloat16 (CPU or CUDA autocast:
    parameters, their gradients and the features handed on stay float32). bfloat16 is for
    processors with native bfloat16 instructions (AVX512-BF16 / AMX, recent GPUs), where it
    runs the Atari CNN about twice as fast; elsewhere it is emulated and over ten times slower.
    ``auto``: bfloat16 where this process's CPU has those instructions
    (:func:`hdtsil.runtime.native_bfloat16`), else float32 (on a GPU, name bfloat16)."""
    init_log_std: float = 0.0
    """Initial log standard deviation of the Gaussian action head."""
    gru_backend: Literal["packed", "torch"] = "packed"
    """GRU unroll with gradients: packed (hand-written backward) or torch (torch's own GRU)."""

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"NetConfig.encoder {self.encoder!r} is not one of {ENCODERS}")
        if self.demo_encoder not in DEMO_ENCODERS:
            raise ValueError(
                f"NetConfig.demo_encoder {self.demo_encoder!r} is not one of {DEMO_ENCODERS}"
            )
        if self.cnn_torso not in CNN_TORSOS:
            raise ValueError(f"NetConfig.cnn_torso {self.cnn_torso!r} is not one of {CNN_TORSOS}")
        if self.cnn_dtype not in CNN_DTYPES:
            raise ValueError(f"NetConfig.cnn_dtype {self.cnn_dtype!r} is not one of {CNN_DTYPES}")
        if self.gru_backend not in GRU_BACKENDS:
            raise ValueError(
                f"NetConfig.gru_backend {self.gru_backend!r} is not one of {GRU_BACKENDS}"
            )
        for name in ("embed_units", "hidden_size", "attention_units", "cnn_units"):
            if getattr(self, name) <= 0:
                raise ValueError(f"NetConfig.{name} must be positive, got {getattr(self, name)}")
        if not self.demo_offset_scale >= 0:
            raise ValueError(
                f"NetConfig.demo_offset_scale must be >= 0, got {self.demo_offset_scale}"
            )
        if not self.mlp_units or any(u <= 0 for u in self.mlp_units):
            raise ValueError(f"NetConfig.mlp_units {self.mlp_units} must be positive sizes")
