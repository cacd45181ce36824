"""Network pieces composed as encoder + core + head (see :mod:`kerb.nets.mlp`)."""

from kerb.nets.attention import GlimpseCore, SoftAttention, SoftAttentionCore, glimpse
from kerb.nets.cnn import Conv1dEncoder, ImageCNN, conv_out_length, fit_conv1d_kernels
from kerb.nets.fusion import SensorFusion, SensorGroup, sensor_groups
from kerb.nets.macs import count_macs, count_params, latency_ms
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
from kerb.nets.recurrent import RecurrentCore, SequenceEncoder, reset_where

__all__ = [
    "ACTIVATIONS",
    "Actor",
    "ActorHead",
    "Conv1dEncoder",
    "Critic",
    "CriticHead",
    "GlimpseCore",
    "ImageCNN",
    "MLPEncoder",
    "QHead",
    "QNetwork",
    "RecurrentCore",
    "SensorFusion",
    "SensorGroup",
    "SequenceEncoder",
    "SoftAttention",
    "SoftAttentionCore",
    "build_mlp",
    "conv_out_length",
    "count_macs",
    "count_params",
    "fit_conv1d_kernels",
    "glimpse",
    "latency_ms",
    "mlp_actor",
    "mlp_critic",
    "mlp_q_network",
    "reset_where",
    "sensor_groups",
]
