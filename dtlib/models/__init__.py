"""Networks and losses: encoders, the ACT policy, Think–Dream–Act, the world model W_φ (§3, App. B–D).

- `vit`: the patch-token ViT shared by the tactile encoder and the world model.
- `encoders`: RGB (ResNet-18 trunk + 1×1 projection), tactile (frozen ViT + residual adapter +
  attention pooling), language (frozen offline sentence encoder) and proprioception.
- `act`: the ACT CVAE policy π_θ with an HSA tap and a dream-token action expert.
- `tda`: Think–Dream–Act (draft → forecaster F_η → final) and the stage losses.
- `ensembling`: online temporal ensembling of action chunks, and the offline average it is tested against.
- `losses`: InfoNCE / HSA, masked ℓ1, KL, L_W and the stage totals, as pure functions.
- `masks`: the temporal and spatial masks of the world model's masked latent prediction.
- `world_model`: W_φ (student ViT, EMA teacher, predictor), building, encoding and loading checkpoints; its
  training loop is `dtlib.train.world_model`.
- `token_cache`: frozen-encoder tokens computed once per frame and stored on disk.
- `batch`: the batch dictionaries the models read, keyed like the episode files.

The short HSA-only training run of notebook 04 is `dtlib.train.hsa_alignment`.
"""

from dtlib.models.act import ACTPolicy, Encoded
from dtlib.models.ensembling import TemporalEnsembler, offline_ensemble
from dtlib.models.tda import Forecaster, ThinkDreamAct, trainable_parameters

__all__ = ["ACTPolicy", "Encoded", "Forecaster", "TemporalEnsembler", "ThinkDreamAct", "offline_ensemble",
           "trainable_parameters"]
