"""Networks: observation encoders, action heads and the trajectory-conditioned policy."""

from hdtsil.nets.config import NetConfig
from hdtsil.nets.encoders import (
    CNNEncoder,
    MLPEncoder,
    NatureCNN,
    NoEncoder,
    ObsEncoder,
    make_encoder,
)
from hdtsil.nets.heads import (
    ActionDist,
    CategoricalDist,
    CategoricalHead,
    DiagGaussianDist,
    GaussianHead,
)
from hdtsil.nets.policy import ActOutput, EvalOutput, PolicyOutput, TrajectoryPolicy

__all__ = [
    "ActOutput",
    "ActionDist",
    "CategoricalDist",
    "CategoricalHead",
    "CNNEncoder",
    "DiagGaussianDist",
    "EvalOutput",
    "GaussianHead",
    "MLPEncoder",
    "NatureCNN",
    "NetConfig",
    "NoEncoder",
    "ObsEncoder",
    "PolicyOutput",
    "TrajectoryPolicy",
    "make_encoder",
]
