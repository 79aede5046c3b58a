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

# %% tags=["parameters"]
PRESET = "cpu"

# %% [markdown]
# # 05 · The tactile world model W_φ: V-JEPA-style pretraining (§3.1.3, App. D)
#
# The paper's W_φ is a V-JEPA 2 ViT-L pretrained on unlabeled tactile sequences and then frozen,
# $z_\tau = W_\phi(I_\tau)$ (Eq. latent_encoder). No hub weights exist offline, so we pretrain our own on
# the simulated tactile streams of both engines — the hybrid dataset of notebook 03, MuJoCo "sim" and
# PyBullet "real" at the paper's 80 : 20 (`data/<preset>/hybrid.txt`) — with the recipe of App. D:
#
# * an **EMA teacher** sees the complete clip and produces target latents; its weights follow the
#   student, $\bar\theta \leftarrow m\bar\theta + (1-m)\theta$, with $m$ rising from `ema_start` to `ema_end`;
# * the **student** sees a temporally masked clip: from a clip of $T$ frames with stride $s$ a horizon
#   $N\in\{1..N_{max}\}$ is drawn and the last $N$ frames are hidden (App. D.3; spatial block masks are an
#   option); a narrow **predictor** with mask tokens and spatio-temporal positions predicts the teacher's
#   latents of the hidden patches;
# * the loss is the squared L2 over the masked indices only (App. D.2):
#   $\mathcal{L} = \sum_{t\in M}\lVert z_{teacher}(t) - \hat z_{student}(t)\rVert_2^2$ (we average over $M$).
#
# Five choices of ours, each measured (recipe study below and `bench/world_model_recipes.py`):
#
# * **Difference input** (`input_reference="no_contact"`, tactile only): the encoder sees the frame minus
#   the simulated sensor's no-contact frame, standardised per channel on the training frames — the
#   GelSight "difference image" most tactile learning works use. On raw frames 99.5 % of the token
#   variance is the static gel and markers, identical in every frame, and the forecasting loss barely
#   touches contact. The reference image and gain are stored with the weights (`ViT.input_reference`,
#   `input_scale`), so Stage 2 loading `encoder.pt` preprocesses identically.
# * **No identity skip** (`predictor_residual=False`, as V-JEPA). Our first cpu recipe added the student's
#   last-context token to each prediction; that pulls z(t) towards z(t+N), a slow-feature objective, and
#   left the teacher where it started (linear CKA 0.996 with its initialisation). Instead
# * **last-context mask tokens** (`mask_tokens="last_context"`): each hidden patch's mask token also carries
#   that patch's token from the last context frame, so "nothing changes" is easy to express without
#   an identity path into the loss; the predictor is 128 wide and 3 blocks deep (V-JEPA's is 384 × 12).
# * **A faster teacher** (`ema_start=0.99`, `ema_end=0.999`; V-JEPA's rises to 1): at 1200 steps the
#   slower EMA left the teacher too close to its initialisation (in-hand probe 0.552 vs 0.589, same split).
# * **More, smaller steps for touch** (`steps=4800`, `batch_size=4` for tactile; the RGB world model keeps
#   `rgb_steps=1200` of `rgb_batch_size=8`): at 1200 steps of 8 clips the slip-direction probe showed no
#   clear gain over random init. Four times the compute gave one (0.904 vs 0.871) but takes about 14 minutes;
#   twice the steps at the old batch did not (0.882); 4800 steps of 4 clips, the compute of 2400 steps of 8,
#   did (0.890, interval +0.003…+0.035), within the 10-minute budget.
#
# One reading had to be chosen: our encoder attends **within a frame** (`encoder_scope="frame"`), so the
# frozen encoder is exactly the per-image map $W_\phi(I_\tau)$ that Stage 2 calls on one tactile image, and
# the temporal structure lives in the predictor (V-JEPA's encoder also attends across frames: option
# `encoder_scope="clip"`). The same recipe pretrains an RGB encoder on the wrist and third-person streams
# (the world-model-target ablation of §4.3). The cpu preset is far smaller than ViT-L (see `dtlib.core.config`).

# %%
import numpy as np
import pandas as pd
import torch

from dtlib.core.config import get_preset
from dtlib.core.paths import data_dir, figures_dir
from dtlib.data.hybrid import ensure_hybrid
from dtlib.eval.attentive_probe import AttentiveProbeConfig
from dtlib.eval.finetune_probe import FinetuneProbeConfig
from dtlib.eval.world_model import (
    eval_clips,
    forecast_curve,
    frame_bank,
    most_changing_clip,
    pixel_features,
    probe_gains,
    probe_table,
    representation_drift,
    retrieval_example,
    sample_frames,
    similarity_maps,
)
from dtlib.figures.world_model import draw_mask, plot_forecast, plot_heatmaps, plot_predictions, plot_training
from dtlib.models.masks import sample_mask
from dtlib.models.world_model import CHECKPOINT, load_encoder, model_from_checkpoint
from dtlib.train.latent_forecast import fit_latent_forecaster
from dtlib.train.world_model import engine_streams, pretrain_from_dataset, split_streams

torch.set_num_threads(2)
preset = get_preset(PRESET)
wm = preset.world_model
FIG = figures_dir(PRESET)
data = ensure_hybrid(PRESET).with_suffix(".txt")  # both engines' episodes (generated when missing)
out = {m: data_dir(PRESET) / f"world_model_{m}" for m in ("tactile", "rgb")}
print(preset.model.tactile_image_hw, wm)

# %% [markdown]
# ## Pretraining (resumes from `data/<preset>/world_model_<modality>/checkpoint.pt` when present)
#
# Same as `python -m dtlib pretrain-world-model --preset cpu --modality tactile` (and `--modality rgb`).
# The collapse watch logs the teacher's per-dimension std and effective rank and stops the run with a
# clear message if they fall below `collapse_std` / `collapse_rank` (vjepa2#56, #74).

# %%
summaries = {m: pretrain_from_dataset(preset, data, out[m], m, progress=False) for m in out}
for m, s in summaries.items():
    h = s["history"]
    print(f"{m}: {len(h)} steps, final loss {h[-1]['loss']:.4f}, pretraining wall time "
          f"{s['train_wall_s']:.0f} s, steps run now {s['steps_run']}, clips/s {s['clips_per_s']:.2f}")
print(f"pretraining wall time, tactile + RGB: {sum(s['train_wall_s'] for s in summaries.values()):.0f} s")

# %%
fig = plot_training({m: s["history"] for m, s in summaries.items()}, wm.collapse_std, wm.collapse_rank)
fig.savefig(FIG / "05_training.png", dpi=120)

# %% [markdown]
# ## The masking scheme on a held-out tactile clip
#
# Grey patches are hidden from the student and are the prediction targets: the last $N$ frames
# (temporal mask, what we train with in this preset) and, with `spatial_mask=True`, also a block tube
# through the context frames.

# %%
streams = {m: split_streams(preset, out[m], m) for m in out}  # both engines: forecasting, the frozen forecaster
models = {m: load_encoder(out[m] / CHECKPOINT) for m in out}
clips = {m: eval_clips(streams[m][1], wm.clip_len, max_clips=256) for m in out}
pick = most_changing_clip(models["tactile"], clips["tactile"], wm.horizon_max)
clip = clips["tactile"][pick]
g = torch.Generator().manual_seed(1)
fig = draw_mask(clip, sample_mask(wm.clip_len, models["tactile"].grid_hw, wm.horizon_max, g))
fig.savefig(FIG / "05_mask_temporal.png", dpi=120)
fig = draw_mask(clip, sample_mask(wm.clip_len, models["tactile"].grid_hw, wm.horizon_max, g, spatial=True,
                                  spatial_scale=wm.spatial_mask_scale), "with the optional spatial block tube")
fig.savefig(FIG / "05_mask_spatial.png", dpi=120)

# %% [markdown]
# ## What the frozen encoder knows: probes held out by episode
#
# Probes from frozen teacher tokens to privileged state never seen in pretraining (tactile: contact
# position, indentation depth, slip direction, in-hand offset; RGB: target-object position and gripper
# pose). Two kinds: **ridge** on pooled tokens (patch mean + a 2 × 2 grid), and V-JEPA's **attentive**
# probe, one learned query cross-attending to all patch tokens (`dtlib.eval.attentive_probe`). "random" is the
# **same network at its initialisation** (snapshot of step 0), so the gap is what pretraining added. R² is
# on held-out episodes (1 is perfect, 0 is predicting the mean). Whether a gain is *clear* is decided by an
# episode bootstrap: held-out episodes are resampled with replacement and the 90 % interval of
# R²(pretrained) − R²(random) must exclude 0. Episodes, not frames, are the unit: the in-hand offset is
# nearly constant within one, so its probe has only as many independent test points as episodes.
#
# The probes are fitted and scored on the **MuJoCo** episodes of the split only (pretraining saw both
# engines). PyBullet's contact model relates the same images to other indentation and shear labels, and a
# single linear map across the two engines mixes both relations: with the probe fitted on both engines,
# the held-out MuJoCo depth R² of the pretrained encoder fell from 0.99 to 0.90 in our runs.

# %%
probe_streams = {m: engine_streams(streams[m], out[m], "mujoco") for m in out}
initial = {m: model_from_checkpoint(out[m] / "snapshot_000000.pt") for m in out}  # the same nets at step 0
attentive = AttentiveProbeConfig(steps=600 if PRESET != "smoke" else 5)
tables = []
for m in out:
    encoders = {"pretrained": models[m], "random": initial[m]}
    tables.append(probe_table(encoders, *probe_streams[m], max_frames=3000 if PRESET != "smoke" else 200,
                              probes=("ridge", "attentive"), reference="random", attentive=attentive))
probes = pd.concat(tables, ignore_index=True)
probes[["target", "encoder", "metric", "value", "probe", "n_train", "n_test"]].to_csv(FIG / "05_probes.csv",
                                                                                    index=False)
gains = probe_gains(probes)
gains.to_csv(FIG / "05_probe_gains.csv")
print(f"clear gains over random init: {int(gains.clear.sum())} of {len(gains)} (target, probe) pairs")
gains.round(3)

# %% [markdown]
# Two references put those numbers in context. **Pixels**: the same ridge probe on each patch's mean
# colour (a 6 × 8 grid for the cpu tactile frames, no encoder at all): where it is already close to 1, the
# target is nearly linear in the image and no encoder can add much. **Drift**: linear CKA between the
# pretrained and the random-init teacher's tokens on the same held-out frames (1 = the representation did
# not move), the teacher's relative weight change, and the share of token variance that lies across frames
# (what changes with contact) rather than across patches (the static gel).

# %%
pixels = probe_table({"pixels": lambda f: pixel_features(f, models["tactile"].grid_hw)}, *probe_streams["tactile"],
                     max_frames=3000 if PRESET != "smoke" else 200)
pixels[["target", "encoder", "metric", "value"]].to_csv(FIG / "05_probes_pixels.csv", index=False)
drift = pd.DataFrame({m: representation_drift(models[m], initial[m], sample_frames(streams[m][1], max_frames=600))
                      for m in out})
drift.to_csv(FIG / "05_drift.csv")
print(pixels[pixels.metric == "r2"].set_index("target")["value"].round(3).rename("pixels R²").to_string())
drift.round(3)

# %% [markdown]
# ## Frozen or fine-tuned: is a missing gain missing from the images, or only from the frozen tokens?
#
# A frozen probe shows what the tokens expose *linearly* (ridge) or through one attention query. Where it
# finds a small gain or none — slip direction, in our runs (the narrowest ridge gain; none under the
# attentive probe) — it cannot say whether the target is absent from the images or only not exposed.
# `dtlib.eval.finetune_probe` answers that: a copy of the encoder and the ridge probe's pooled linear head are
# trained **end to end** on the target, from each start, with the same frames, steps, batches and seed.
# From the random init it is the supervised ceiling of this architecture on these episodes; the gap
# between the two starts is what pretraining made easier to learn. The paper keeps W_φ frozen (§3.1.3):
# this is a diagnostic, not a change to Stage 2. (About 2.5 of the notebook's 5.5 minutes on the cpu preset,
# so only for slip direction.)

# %%
finetune = FinetuneProbeConfig(steps=600 if PRESET != "smoke" else 3)
tuned = probe_table({"pretrained": models["tactile"], "random": initial["tactile"]}, *probe_streams["tactile"],
                    targets=("slip_direction",), max_frames=3000 if PRESET != "smoke" else 200,
                    probes=("finetune",), reference="random", finetune=finetune)
tuned.to_csv(FIG / "05_probes_finetune.csv", index=False)
probe_gains(tuned).round(3)

# %% [markdown]
# ## Forecasting: is ẑ(t+N) closer to the teacher's z(t+N) than "nothing changes", z(t)?
#
# On held-out clips the last N frames are hidden; we compare the predicted latent of the last frame with
# the teacher's latent of that frame, and with the copy baseline z(t) of the last context frame.
#
# Two predictors answer. **pretraining** is the predictor trained jointly with the encoder: it reads the
# *student's* context tokens and chased a teacher that moved at every step, so part of its error is the
# student→teacher mapping. **frozen** is `dtlib.train.latent_forecast`: V-JEPA 2's second phase (freeze the
# encoder, train a predictor on its own tokens), without actions. It predicts the change,
# $\hat z(t+k) = \bar z(t) + \Delta(\bar z_{\text{context}})$, with Δ's output layer zero-initialised,
# so before training it *is* the copy baseline; it is fitted on the training episodes only
# (`preset.latent_forecast`, teacher tokens cached), and judged here on held-out ones.

# %%
forecasters = {m: fit_latent_forecaster(models[m], streams[m][0], preset, out[m])[0] for m in out}
horizons = range(1, wm.horizon_max + 1)  # the N pretraining trained on
curves = {m: pd.concat([forecast_curve(models[m], clips[m], horizons).assign(predictor="pretraining"),
                        forecast_curve(models[m], clips[m], horizons, forecaster=forecasters[m]).assign(
                            predictor="frozen")], ignore_index=True) for m in out}
forecast = pd.concat([c.assign(modality=m, horizon_steps=c.horizon * wm.clip_stride) for m, c in curves.items()],
                     ignore_index=True)
forecast.to_csv(FIG / "05_forecast.csv", index=False)
fig = plot_forecast(curves, wm.clip_stride)
fig.savefig(FIG / "05_forecast.png", dpi=120)
forecast

# %% [markdown]
# ## Embedding heatmaps across training (paper Fig. heatmap)
#
# Per patch of the hidden future frames of the clip above: cosine similarity between the predicted latent
# and the teacher's latent, at snapshots from initialisation to the end of pretraining. Each snapshot is
# scored against its own teacher.

# %%
snaps = sorted(out["tactile"].glob("snapshot_*.pt"))
steps, maps = similarity_maps(snaps, clip, wm.horizon_max)
fig = plot_heatmaps(steps, maps)
fig.savefig(FIG / "05_heatmaps.png", dpi=120)
print("mean cosine per snapshot:", dict(zip(steps, maps.mean(axis=(1, 2, 3)).round(3), strict=True)))

# %% [markdown]
# ## What the prediction retrieves (paper Fig. predictions)
#
# Top: the true future tactile frames of the held-out clip. Middle: the training frame whose teacher latent
# is nearest to the predicted latent ẑ(t+k). Bottom: the same retrieval for the copy baseline z(t), which
# by construction shows one frame for every k. We have no decoder; retrieval is our window into the latents.

# %%
bank_frames, bank_tokens = frame_bank(models["tactile"], streams["tactile"][0], max_frames=2000)
ex = retrieval_example(models["tactile"], clip, wm.horizon_max, bank_frames, bank_tokens)
fig = plot_predictions(ex["context"], ex["truth"], ex["retrieved"], ex["copy"])
fig.savefig(FIG / "05_predictions.png", dpi=120)
err = np.abs(ex["retrieved"].astype(float) - ex["truth"]).mean()
err_copy = np.abs(ex["copy"].astype(float) - ex["truth"]).mean()
print(f"mean |pixel| error of the retrieved frames vs truth: {err:.1f} (copy baseline {err_copy:.1f})")

# %% [markdown]
# ## What this run measured
#
# The summary below is printed from the tables above (`gains`, `tuned`, `forecast`, `drift`, `pixels`), so it
# always states this run's numbers. Ridge and attentive probes: R² of the pretrained vs the random-init
# encoder on MuJoCo held-out episodes, the 90 % episode-bootstrap interval of the gain ("clear" when it
# excludes 0) and how many times less variance the pretrained encoder leaves unexplained; the raw-pixel
# probe in brackets. Forecasting: the error of the last hidden frame's latent relative to the copy baseline
# z(t) (negative = better than "nothing changes").

# %%
from IPython.display import Markdown, display

from dtlib.eval.report import world_model_summary
from dtlib.train.world_model import modality_recipe

display(Markdown(world_model_summary(
    PRESET, {m: modality_recipe(wm, m) for m in out}, {m: s["train_wall_s"] for m, s in summaries.items()},
    summaries["tactile"]["split"], gains, tuned, forecast, drift, pixels)))

# %% [markdown]
# How we read the cpu preset's run (the smoke preset trains for a few steps and shows nothing of this):
#
# * **Probes.** Under the ridge probe pretraining adds to every target beyond the same network at its
#   initialisation, most on indentation depth and the RGB object position, least on slip direction (the
#   narrowest interval). The attentive probe reads more from the random network too and shrinks the gaps:
#   what pretraining added is mostly what a mean and a 2 × 2 grid of tokens expose linearly; one attention
#   query finds much of it in the random network as well.
# * **Fine-tuned**, the network learns slip direction better from the pretrained weights than from random
#   init: shear is in the images, and pretraining moved the encoder towards it further than its frozen
#   tokens show.
# * **Forecasting.** Both predictors beat "nothing changes" at every tactile N. For RGB the frozen forecaster
#   beats copying at every N, while the pretraining predictor is worse one frame ahead: its error includes
#   mapping the student's tokens into the teacher's space, which the frozen forecaster does not have to do.
# * **Recipe study** (`figures/05_recipe_study.csv` from `bench/world_model_recipes.py`, not recomputed here;
#   the `split` column says which episodes). Our first recipe (raw frames, identity skip) forecast better
#   than copying at every N but left the encoder where it started: probes were within 0.01 R² of random init,
#   and linear CKA with the initialisation was 0.996 (the current recipe's is in the drift line above). On the
#   current split, at 1200 steps of 8 clips, the faster EMA we adopted raised the in-hand probe from 0.552 to
#   0.589; spatial block masks raised contact position to 0.973 but made the pretraining predictor 35 % worse
#   than copying at N = 1; layer-normed targets changed nothing (the teacher's output is already layer-normed).
#   None of these gave slip direction a clear gain (0.876–0.878 vs 0.871). Compute did: 2400 steps of 8 clips
#   0.882 (not clear), 4800 of 8 0.904 (clear, but 1046 s for touch alone on a shared machine), 4800 of 4 0.890
#   (clear, the compute of 2400 of 8; adopted).
#
# The paper reports no such probes; it claims a W_φ that "knows contact physics". Ours has learned contact
# geometry, part of the in-hand state and the direction of shear beyond a random ViT, under the linear
# probe, and its latents are predictable beyond copying. The slip-direction gain is the smallest, and an
# attentive probe does not see it.
