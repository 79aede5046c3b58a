# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 06 · Stage 1 and Stage 2: training the policies (§3.1–3.2, Alg. 1, App. B)
#
# DreamTacVLA trains its policy $\pi_\theta$ in two stages (Alg. 1). Both read the hybrid dataset of notebook 03
# (`data/<preset>/hybrid.txt`, MuJoCo "sim" and PyBullet "real" at 80 : 20) and the frozen tactile world model
# $W_\phi$ of notebook 05 (`data/<preset>/world_model_tactile/encoder.pt`), which is also the tactile encoder.
#
# **Stage 1 — no dreaming.** The encoders $E_\psi$ produce the aligned state $H_{align}^{(t)}$; the action expert
# decodes an $H$-step chunk with the *null dream* $H_{null}$ (zeros here, `learned_null=False`) in the place the
# dream will take later:
#
# $$\hat a_t = \pi_\theta(H_{align}^{(t)}, H_{null}),\qquad
#   \mathcal L_{\text{Stage 1}} = \lambda_a\big(\mathcal L_{action} + \beta_{KL}\,\mathrm{KL}\big)
#   + \lambda_{HSA}\,\mathcal L_{HSA},\qquad
#   \mathcal L_{action} = \tfrac1H\textstyle\sum_j \lVert \hat a_j - a_j\rVert_1 .$$
#
# (Alg. 1 writes a diffusion loss; App. B's policy is ACT, a CVAE, so the action loss is ACT's masked ℓ1 plus
# β_KL·KL.) $\mathcal L_{HSA}$ is the InfoNCE alignment of notebook 04; the variants without HSA leave it out.
#
# **Stage 2 — Think–Dream–Act.** $W_\phi$ stays frozen; a forecasting MLP $F_\eta$ is trained from scratch next
# to the fine-tuned policy:
#
# $$a_{draft} = \mathrm{sg}\big(\pi_\theta(H_{align}, H_{null})\big),\quad
#   H_{dream} = F_\eta\big(z_\tau(t), a_{draft}[:N]\big),\quad a_{final} = \pi_\theta(H_{align}, H_{dream}),$$
# $$\mathcal L_W = \lVert H_{dream} - \mathrm{sg}(W_\phi(I_\tau(t+N)))\rVert_2^2,\qquad
#   \mathcal L_{\text{Stage 2}} = \lambda_a\big(\mathcal L_{action}(a_{final}) + \beta_{KL}\mathrm{KL}\big)
#   + \lambda_{HSA}\mathcal L_{HSA} + \lambda_W\mathcal L_W .$$
#
# The draft is under a stop-gradient: neither $\mathcal L_W$ nor the final action loss reaches the policy through
# it; the action loss is the dream-conditioned final's. $z_\tau$ is the mean $W_\phi$ patch token per sensor.
#
# The study's five policies (`dtlib.policies.tda`): `act` (cameras only), `act_tactile` (+ touch),
# `hsa_only` (+ $\mathcal L_{HSA}$), `dream_only` (`act_tactile` + Stage 2) and `full` (`hsa_only` + Stage 2,
# DreamTacVLA). `hsa_only` *is* `full`'s Stage 1 and `act_tactile` *is* `dream_only`'s, so Stage 2 of those two
# starts from their twin's Stage-1 checkpoint (`--init`).

# %% tags=["parameters"]
PRESET = "cpu"

# %%
import pandas as pd
import torch

from dtlib.core.config import get_preset
from dtlib.core.paths import figures_dir
from dtlib.data.hybrid import ensure_hybrid
from dtlib.eval import offline
from dtlib.policies import load_policy
from dtlib.policies.tda import VARIANTS
from dtlib.train import hsa_alignment as hp
from dtlib.train.policy import ensure_policies, initial_policy

torch.set_num_threads(2)
preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
STRIDE = 4  # evaluate every STRIDE-th control step of the held-out episodes
NEAR_MM = 20.0  # the second action-error table: only steps where the held object is this close to where it ends
print(preset.train)

# %% [markdown]
# ## Training (or finding) the five runs
#
# `ensure_policies` runs, for each variant that has no finished run yet, exactly the command line
#
# ```
# python -m dtlib train --variant V --preset P --data data/P/hybrid.txt --out data/P/policies/V
#        (+ --init data/P/policies/act_tactile for dream_only, --init data/P/policies/hsa_only for full)
# ```
#
# so runs started from the shell are found and reused: a finished stage is skipped, an interrupted one resumes
# from its `last/` checkpoint and repeats the uninterrupted losses exactly. It builds the hybrid dataset and the
# tactile world model first when they are missing. Each run folder holds `stage<k>/{log.csv, best/, last/}`.

# %%
runs = ensure_policies(PRESET)
data = ensure_hybrid(PRESET).with_suffix(".txt")
policies = {v: load_policy(offline.final_checkpoint(runs[v])) for v in VARIANTS}
val_fraction = offline.trainer_val_fraction(policies["full"])
for v, p in policies.items():
    where = offline.final_checkpoint(runs[v]).relative_to(runs[v].parent)
    print(f"{v:12s} stage {p.stage}, {p.provenance.get('step')} steps, best val loss "
          f"{p.provenance.get('best_val'):.4f} — policies/{where}")

# %% [markdown]
# ## Loss curves
#
# The total loss of every run, training steps (rolling mean) and validations on the held-out episodes. Stage 2
# panels hold only `dream_only` and `full`: their Stage 1 is the curve of their twin in the left panel.

# %%
curves = offline.loss_curves(runs)
curves.to_csv(FIG / "06_loss_curves.csv", index=False)
fig = offline.plot_loss_curves(curves)
fig.savefig(FIG / "06_loss_curves.png", dpi=120)
last = curves[curves.split == "val"].groupby(["run", "stage"]).last()[["step", "loss", "l1", "hsa", "world"]]
last

# %% [markdown]
# ## What Stage 1's L_HSA did to the encoder
#
# The similarity between a sensor's tapped tactile token and every wrist-camera token (notebook 04's maps), on
# frames of held-out episodes, for the `hsa_only` Stage-1 checkpoint (= `full`'s Stage 1) and for the same model
# at initialisation (`initial_policy`: the seeded start the trainer built). Both see the proprioception
# normalised with the trained policy's statistics and the episodes' instructions. The table adds `act_tactile`,
# trained on the action loss alone, so that what HSA added can be told from what the action loss did; "hit
# rate" is the fraction of visible sensors whose most similar token lies inside the projected box, "chance"
# that of a random token.

# %%
frames, instructions = offline.held_out_frames(data, n=48 if PRESET != "smoke" else 12, val_fraction=val_fraction)
stage1 = policies["hsa_only"]  # its only stage: the Stage 1 that full's Stage 2 started from
start = initial_policy("hsa_only", PRESET)
hsa = {"initialisation": offline.hsa_similarity(start, frames, instructions, normalizer=stage1.normalizer),
       "hsa_only Stage 1": offline.hsa_similarity(stage1, frames, instructions),
       "act_tactile Stage 1 (no HSA)": offline.hsa_similarity(policies["act_tactile"], frames, instructions)}
hit = offline.hsa_table(hsa)
hit.to_csv(FIG / "06_hsa_hit_rate.csv", index=False)
picks = [i * (len(frames) // 3) for i in range(3)]  # frames of different held-out episodes
fig = hp.plot_heatmaps(frames, picks, hsa["initialisation"], hsa["hsa_only Stage 1"], stage1.model.policy.grid_hw)
fig.savefig(FIG / "06_hsa_maps.png", dpi=120)
hit.round(3)

# %% [markdown]
# ## The dream against the real future, over one held-out episode
#
# For `full` after Stage 2, at every step $t$ of a held-out episode: the dream $H_{dream}$, the frozen world
# model's latent of the real tactile frame $N$ steps later $z_\tau(t+N)$, and the copy baseline $z_\tau(t)$
# ("nothing changes"). Top: their distances to the real future; bottom: the three latents on the first
# principal component of the real ones.

# %%
episode = offline.held_out_split(offline.episode_infos(data), val_fraction)["val"][0].path
trace = offline.dream_trace(policies["full"], episode)
fig = offline.plot_dream_trace(trace)
fig.savefig(FIG / "06_dream_trace.png", dpi=120)
err = trace.errors()
print(f"{episode.name}: mean ‖dream − real future‖ {err['dream'][trace.valid].mean():.4f}, "
      f"mean ‖copy − real future‖ {err['copy'][trace.valid].mean():.4f}, dream closer at "
      f"{(err['dream'] < err['copy'])[trace.valid].mean():.0%} of the steps")

# %% [markdown]
# ## What the dream looks like: a retrieval, not a rendering
#
# There is no decoder from latents to images. For the steps of that episode where the real tactile latent
# changes most, the rows show the real tactile frame at $t$, the real frame at $t+N$ (ground truth), and the
# **real training frame** (from the training episodes, never the held-out ones) whose $W_\phi$ latent is nearest
# to the dream and to the copy latent. A retrieved frame shows which real contact state the latent is closest
# to; it is not what the model "drew".

# %%
bank_frames, bank_latents = offline.tactile_bank(policies["full"], data, max_frames=2000 if PRESET != "smoke" else 200,
                                                 val_fraction=val_fraction)
fig = offline.plot_retrieval(trace, bank_latents, bank_frames, offline.retrieval_steps(trace, 6))
fig.savefig(FIG / "06_dream_retrieval.png", dpi=120)

# %% [markdown]
# ## Offline action errors on held-out episodes
#
# At every `STRIDE`-th step of every held-out episode (the trainer's validation split), each policy predicts a chunk
# from the stored observation in inference mode (eval, no gradient, CVAE latent 0; Think–Dream–Act for
# `dream_only` and `full`), and we take the mean absolute error against the expert's chunk: position (mm),
# rotation-vector components (deg), gripper opening (mm). The references ignore the observation: per task, the
# training episodes' mean chunk at the same **normalised time** $t/T$ (`mean trajectory`: it reads the held-out
# episode's length $T$, i.e. when the expert finished, an oracle on timing) and at the same **absolute step** $t$
# (`mean trajectory (absolute t)`: what a replay of the average demonstration gives). A policy that does not beat
# the second has learned nothing an open-loop replay would not give.
#
# Over all steps the errors are dominated by the transport's large moves, which the expert times by the clock: a
# time table replays them and a policy, which sees no clock, must read the phase from its inputs. The second table
# scores only the steps where the held object is within `NEAR_MM` of where the episode leaves it (the approach, the
# fit and what follows; `offline.near_fit_steps` reads the privileged poses): the phase closed loop fails in.

# %%
phases = (None, NEAR_MM)
errors = pd.concat([offline.action_errors(p, data, PRESET, stride=STRIDE, near_mm=near)
                    for near in phases for p in policies.values()]
                   + [offline.mean_trajectory_errors(data, PRESET, chunk=preset.model.chunk, stride=STRIDE,
                                                     val_fraction=val_fraction, clock=clock, near_mm=near)
                      for near in phases for clock in offline.CLOCKS], ignore_index=True)
errors.to_csv(FIG / "06_action_errors.csv", index=False)
for phase, name in zip(dict.fromkeys(errors.phase), ("06_action_errors.png", "06_action_errors_near.png"),
                       strict=True):
    offline.plot_action_errors(errors, phase).savefig(FIG / name, dpi=120)
errors[errors.task == "all"].pivot(index="model", columns="phase", values="pos_mm").round(3)

# %%
for phase, table in errors.groupby("phase", sort=False):
    overall = table[table.task == "all"].set_index("model")[list(offline.UNITS)]
    for name in offline.CLOCKS.values():
        ratio = overall / overall.loc[name]
        for model, row in ratio.drop(index=list(offline.CLOCKS.values())).iterrows():
            verdict = "beats" if (row < 1).all() else "does NOT beat"
            print(f"[{phase}] {model:12s} {verdict} {name}: error ÷ baseline "
                  + ", ".join(f"{c} {row[c]:.2f}" for c in offline.UNITS))

# %% [markdown]
# ## The dream against "nothing changes", on every held-out episode
#
# For the two dreaming variants: the distance of $H_{dream}$ to the real future latent $W_\phi(I_\tau(t+N))$
# against that of the copy $z_\tau(t)$, over the held-out steps whose $t+N$ lies inside the episode (L2, the
# mean squared error per dimension that $\mathcal L_W$ minimises, and how often the dream is the closer one).

# %%
dreams = pd.concat([offline.dream_errors(policies[v], data, PRESET, stride=STRIDE) for v in ("dream_only", "full")],
                   ignore_index=True)
dreams.to_csv(FIG / "06_dream_errors.csv", index=False)
for r in dreams[dreams.task == "all"].itertuples():
    print(f"{r.model}: dream L2 {r.dream_l2:.4f} vs copy {r.copy_l2:.4f} ({r.dream_l2 / r.copy_l2 - 1:+.1%}); "
          f"dream closer at {r.dream_better_fraction:.0%} of {r.n_samples} steps")
dreams.round(4)

# %% [markdown]
# ## What differs from the paper
#
# * The paper fine-tunes a CLIP ViT-L inside an LLM and trains ~20 000 steps on a GPU; this preset trains a
#   small ACT over frozen ResNet-18 and tactile-ViT tokens for the steps printed at the top of the notebook.
# * These are offline errors on stored observations: the policy never sees the consequences of its own
#   actions. Closed-loop success rates (the paper's tables) are notebook 07's.
# * The smoke preset trains each stage for a handful of steps: its numbers show that the pipeline runs, not what
#   the policies learn.
