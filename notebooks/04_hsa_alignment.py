# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 — Hierarchical Spatial Alignment (HSA)
#
# DreamTacVLA sees the world at three scales: the third-person camera (**macro**), the wrist camera
# (**local**) and the two fingertip tactile images (**micro**). HSA (§3.1.1, App. C) teaches the
# encoder *where* the tactile sensor is in each camera image. With the sensor pose from forward
# kinematics and the camera calibration, each gel pad projects to a box $\mathcal{B}_w^{(t)}$ in the wrist
# image and $\mathcal{B}_{tp}^{(t)}$ in the TPV image (notebook 01). From an intermediate layer of the
# policy's transformer encoder we take
#
# * $h_\tau$ — the sensor's tactile token (one pooled token per sensor, after the residual adapter
#   $z' = z + \alpha\,\mathrm{MLP}(\mathrm{LN}(z))$ and attention pooling, App. B),
# * $h_w$, $h_{tp}$ — the mean of the wrist / TPV tokens inside the box,
#
# and pull them together with InfoNCE (Eq. hsa_w_loss):
#
# $$\mathcal{L}_{\text{HSA-W}} = -\log \frac{\exp(h_\tau\cdot h_w/\kappa)}
#   {\exp(h_\tau\cdot h_w/\kappa) + \sum_{i=1}^{N_k}\exp(h_\tau\cdot h^{neg}_{w,i}/\kappa)},
# \qquad \mathcal{L}_{\text{HSA}} = \mathcal{L}_{\text{HSA-W}} + \alpha(t)\,\mathcal{L}_{\text{HSA-TP}},$$
#
# with hard negatives = the tokens of the same image *outside* the box, in-batch negatives = the other
# frames' in-box means, $\kappa = 0.07$ fixed, and the TPV term weighted by the visibility $\alpha(t)$
# (App. C.4). Frames whose box selects no token are masked out. Our reading: the dot products are
# between L2-normalised vectors (cosine similarity) — with $\kappa = 0.07$ raw dot products of
# unnormalised tokens would saturate; the paper does not say.

# %% tags=["parameters"]
PRESET = "cpu"

# %%
import pandas as pd
import torch

from dtlib.core.config import get_preset
from dtlib.core.paths import figures_dir
from dtlib.models.act import ACTPolicy
from dtlib.models.encoders import TactileHead
from dtlib.train import hsa_alignment as hp

preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
N_TRAIN, N_TEST, STEPS = {"smoke": (32, 16, 40)}.get(PRESET, (192, 64, 300))
_ = torch.manual_seed(0)

# %% [markdown]
# ## 1. Frames and the three views
#
# `load_frames` samples control steps of this preset's dataset (generating it when missing) that have a
# visible wrist box; every figure title names the dataset folder.

# %%
frames = hp.load_frames(preset, n=N_TRAIN + N_TEST, seed=0)
print(frames.source, "—", len(frames), "frames")
fig = hp.plot_views(frames, 0)
fig.savefig(FIG / "04_three_views.png", dpi=130)

# %% [markdown]
# ## 2. Which tokens a box selects
#
# The RGB tokens form the ResNet-18 trunk's grid (stride $2^{L+1}$ after stage $L$); App. C.3 gives two
# rules: tokens whose **patch centre** lies inside the box (`center`), and the **floor-index interval**
# $\lfloor x_0/p\rfloor \ldots \lfloor x_1/p\rfloor$ of patches the box touches (`overlap`). `center`
# selects fewer tokens; a box smaller than a patch selects none by `center`, so it falls back to
# `overlap` (never an empty, NaN-producing selection for a visible sensor). The paper's text divides by 14
# while announcing patch 16 (notebook 01); here the patch size is whatever the grid implies.

# %%
policy = ACTPolicy(preset.model)
print("RGB token grid", policy.grid_hw, "| HSA rule used for training:", preset.model.hsa_rule,
      "| tapped encoder layer", preset.model.hsa_layer, "of", preset.model.enc_layers)
fig = hp.plot_token_rules(frames, 0, policy.grid_hw)
fig.savefig(FIG / "04_token_rules.png", dpi=130)

# %% [markdown]
# ## 3. The tactile adapter's size
#
# App. B: "only ~1.5 M additional trainable parameters per tactile encoder"; §4: "5.5 M trainable
# parameters (1.8 % overhead)". Counting both: the residual adapter alone is ≈ 1.3 M at $D = 1024$,
# adapter + the 8-head attention pooling ≈ 5.5 M — the two numbers agree once pooling is counted.

# %%
paper_head = TactileHead(get_preset("paper").model)
counts = pd.DataFrame({
    "adapter": [sum(p.numel() for p in paper_head.adapter.parameters()),
                sum(p.numel() for p in policy.tactile.heads[0].adapter.parameters())],
    "attention pooling": [sum(p.numel() for p in paper_head.pool.parameters()),
                          sum(p.numel() for p in policy.tactile.heads[0].pool.parameters())],
}, index=["paper (D = 1024)", f"{PRESET} (D = {preset.model.tactile_dim})"])
counts["adapter + pooling, per sensor"] = counts.sum(axis=1)
print(f"paper preset: {counts.iloc[0, 2] / 1e6:.3f} M trainable adapter + pooling parameters per sensor")
counts

# %% [markdown]
# ## 4. A short HSA-only training run
#
# We train only $\mathcal{L}_{\text{HSA}}$ (no action loss) of this preset's policy: the frozen RGB trunks
# and tactile ViT (random-initialised, seeded — no pretrained weights exist offline here) stay fixed, their
# features are computed once; the 1×1 projections, the tactile adapters + pooling and the encoder layers up to
# the tap learn. We evaluate on **held-out** frames: the InfoNCE loss, and how often the image token most
# similar to $h_\tau$ lies inside the sensor's box ("hit rate"; a random token hits with the fraction of the
# grid the box covers, "chance").

# %%
feat = hp.frozen_features(policy, frames)
train, test = feat.subset(range(N_TRAIN)), feat.subset(range(N_TRAIN, N_TRAIN + N_TEST))
before = hp.evaluate(policy, test)
history = hp.train_hsa(policy, train, steps=STEPS, batch_size=16, lr=1e-3, seed=0)
after = hp.evaluate(policy, test)
rows = {}
for view, mask in (("wrist", test.wrist_mask), ("tpv", test.tpv_mask)):
    rows[view] = {"chance": hp.chance_rate(mask), "hit rate untrained": hp.hit_rate(before[f"sim_{view}"], mask),
                  "hit rate after HSA": hp.hit_rate(after[f"sim_{view}"], mask),
                  "L_HSA term untrained": float(before[f"hsa_{view}"]),
                  "L_HSA term after": float(after[f"hsa_{view}"])}
pd.DataFrame(rows).T.round(3)

# %%
fig = hp.plot_loss(history)
fig.savefig(FIG / "04_hsa_loss.png", dpi=130)

# %% [markdown]
# ## 5. Tactile → token similarity
#
# The cosine similarity between the left sensor's tactile token $h_\tau$ and every wrist token (held-out
# frames), before and after training; the cyan rectangle is the projected sensor box.

# %%
fig = hp.plot_heatmaps(frames, [N_TRAIN + i for i in range(3)], before, after, policy.grid_hw, sensor=0,
                       offset=N_TRAIN)
fig.savefig(FIG / "04_similarity_heatmaps.png", dpi=130)

# %% [markdown]
# ## What differs from the paper
#
# * The paper aligns tokens of a CLIP ViT-L/14 inside an LLM backbone; we tap an intermediate layer of the
#   ACT transformer encoder over ResNet-18 RGB tokens (App. B's visual encoders), so the token grid is the
#   ResNet's, not 16×16.
# * No pretrained weights can be downloaded here: the RGB trunks and the tactile ViT are seeded random
#   networks (local weight files can be given in `ModelConfig.rgb_weights` / `tactile_weights`). The
#   hit rates above are what such encoders plus a trainable head reach after a few hundred steps; they are
#   not the paper's numbers.
