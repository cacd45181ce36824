"""Network pieces composed as encoder + core + head (see :mod:`kerb.nets.mlp`)."""

from kerb.nets.mlp import (
    ACTIVATIONS,
    Actor,
    ActorHead,
    Critic,
    CriticHead,
    MLPEncoder,
    QHead,
    QNetwork,
    build_mlp,
    mlp_actor,
    mlp_critic,
    mlp_q_network,
)

__all__ = [
    "ACTIVATIONS",
    "Actor",
    "ActorHead",
    "Critic",
    "CriticHead",
    "MLPEncoder",
    "QHead",
    "QNetwork",
    "build_mlp",
    "mlp_actor",
    "mlp_critic",
    "mlp_q_network",
]
