"""Encoders, the ACT policy, Think–Dream–Act and temporal ensembling (§3, App. B–C).

- `encoders`: RGB (ResNet-18 trunk + 1×1 projection), tactile (frozen ViT + residual adapter +
  attention pooling), language (frozen offline sentence encoder) and proprioception.
- `act`: the ACT CVAE policy π_θ with an HSA tap and a dream-token action expert.
- `tda`: Think–Dream–Act (draft → forecaster F_η → final) and the stage losses.
- `ensembling`: online temporal ensembling of action chunks.
- `token_cache`: frozen-encoder tokens computed once per frame and stored on disk.
- `hsa_probe`: a short HSA-only training run for notebook 04.
"""

from dtlib.models.act import ACTPolicy, Encoded
from dtlib.models.ensembling import TemporalEnsembler, offline_ensemble
from dtlib.models.tda import Forecaster, ThinkDreamAct, trainable_parameters

__all__ = ["ACTPolicy", "Encoded", "Forecaster", "TemporalEnsembler", "ThinkDreamAct", "offline_ensemble",
           "trainable_parameters"]
