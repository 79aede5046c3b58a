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
# # 08 · Ablations (§4.3)
#
# The paper's ablation section claims that the tactile world-model target helps most, that a larger world model
# helps, and that success rises with data and levels off. It also leaves design choices open (DESIGN.md: λ_HSA is
# 0.1 in the draft text and 1.0 in the table; the box → token rule; H_null; the dream horizon N; the temperature κ).
#
# Every cell below is trained with notebook 06's recipe (`python -m dtlib train`) and evaluated closed loop in
# MuJoCo with notebook 07's protocol (`python -m dtlib evaluate`: evaluation seeds disjoint from training, chunk
# execution), by one resumable call (`dtlib.eval.ablations.run_grid`, `python -m dtlib ablations`). A cell is
# skipped when it is done and finished when a kill interrupted it. Every rate carries its trial count and Wilson
# 95 % interval; a cell "beats" full only where the exact McNemar test on the paired seeds says so, otherwise the
# table says **no measurable difference**.
#
# The grids: our design choices, the data size, the world-model target (what the dream predicts) and the
# world-model size.

# %% tags=["parameters"]
PRESET = "cpu"
TRIALS = 30  # MuJoCo trials per task per cell (the minimum)
TASKS = "peg_in_hole,usb_insert"  # the paper's size ablation used two tasks; "all" for the four
GRIDS = "design,data,world_model_target,world_model_size"  # which grids of dtlib.eval.ablations.GRIDS to run
ENVS = 4  # episodes side by side per evaluation process

# %%
import matplotlib.pyplot as plt
import pandas as pd
import torch
from IPython.display import display

from dtlib.core.paths import ROOT, data_dir, figures_dir
from dtlib.data.hybrid import ensure_hybrid
from dtlib.eval import ablations as A
from dtlib.figures import ablations as F
from dtlib.train.policy import ensure_world_model

torch.set_num_threads(1)
FIG = figures_dir(PRESET)
smoke = PRESET == "smoke"
grids = [g for g in GRIDS.split(",") if g]
data = ensure_hybrid(PRESET).with_suffix(".txt")
world = ensure_world_model(PRESET, data)  # notebook 05's W_φ (pretrained here when this notebook runs alone)
world_rgb = ensure_world_model(PRESET, data, modality="rgb") if "world_model_target" in grids else None  # 05's RGB
cells = {g: (A.GRIDS[g][:2] if smoke else A.GRIDS[g]) for g in grids}  # smoke: two cells a grid, a few steps
tasks, trials = ("peg_in_hole", 1) if smoke else (TASKS, TRIALS)
print({g: [c.name for c in cs] for g, cs in cells.items()}, "tasks:", tasks, "trials:", trials)

# %% [markdown]
# ## Design choices
#
# `full` as configured against one change at a time: λ_HSA = 0.1 (the draft text) instead of 1.0 (the table), the
# overlap token rule instead of the centre rule, a learned H_null instead of zeros, a dream horizon N of 1 or 3
# instead of 5, and κ = 0.2 instead of 0.07.

# %%
tables = {}
for g, cs in cells.items():
    root = data_dir(PRESET) / "ablations" / g
    tables[g] = A.run_grid(cs, PRESET, data, root, tasks=tasks, trials=trials, envs=ENVS, world_model=world,
                           world_model_rgb=world_rgb)
    tables[g].to_csv(FIG / f"08_{g}.csv", index=False)
if "design" in tables:
    design = tables["design"]
    paired = F.write_bars_and_paired(design, data_dir(PRESET) / "ablations" / "design", "full",
                                     "design choices (pooled over the tasks)", FIG, "08_design")
    plt.show()
    display(design[design.task == "average"])
    display(paired)

# %% [markdown]
# ### The design grid that was run on this machine
#
# The grid above at `PRESET = "cpu"` trains on the cpu preset's own data and has not been run. What was run
# (`scripts/experiments/dart_grid.py --grid design`, docs/TRAINING.md §36) is the same six changes on top of the
# study's best recipe on the DART demonstrations (`data/cpu_dart`: the fine in-domain trunk, the first chunk step
# weighted 20×, bf16), each cell trained once (seed 0) and evaluated on MuJoCo seeds 0–29 of all four tasks against
# `full` of that recipe on the same seeds (exact McNemar). Retraining alone moves a row by up to 9 of 200 successes
# (TRAINING §32), so one training run a cell resolves only large effects.

# %%
measured = ROOT / "figures" / "08_design_dart.csv"
if measured.is_file():
    design_dart = pd.read_csv(measured)
    F.plot_cells(design_dart.assign(cell=design_dart.choice), "design choices (cpu, DART data, MuJoCo)")
    plt.show()
    display(design_dart[design_dart.task == "average"][["choice", "successes", "trials", "rate", "lo", "hi",
                                                        "train_s", "eval_s"]])
    display(pd.read_csv(measured.with_name("08_design_dart_paired.csv")))

# %% [markdown]
# ## Data size
#
# Nested subsets by episode (`dtlib.eval.ablations.data_subset`, one fixed shuffle per task: each fraction holds
# the smaller ones), for `full` and `act_tactile`, so the curve shows whether touch's advantage grows or shrinks
# with data; plus the paper's "only 50 demonstrations" point for `full`.

# %%
if "data" in tables:
    curve = tables["data"]
    F.plot_data_curve(curve).savefig(FIG / "08_data.png", dpi=120)
    plt.show()
    display(curve[curve.task == "average"])

# %% [markdown]
# ### The data line that was run on this machine
#
# The whole grid at `PRESET = "cpu"` is 24 cells on the cpu preset's own data, hours of training on 2 cores, and has
# not been run. What was run (`scripts/experiments/data_size.py`, docs/TRAINING.md §34) is the data line of
# `act_tactile` and `full` with the study's best recipe on the DART demonstrations (`data/cpu_dart`: the fine
# in-domain trunk, the first chunk step weighted 20×, bf16), 20 / 40 / 60 / 80 / 100 % of each task's
# demonstrations, each cell trained once (seed 0) and evaluated on MuJoCo seeds 0–29 of all four tasks. The
# committed CSVs below are that run's; the paired table tests each fraction against its variant on all the data,
# and `full` against `act_tactile` at the same fraction (exact McNemar on the same seeds). Retraining alone moves a
# row by up to 9 of 200 successes (TRAINING §32), so a single-seed line resolves only large effects.

# %%
measured = ROOT / "figures" / "08_data_dart.csv"
if measured.is_file():
    dart = pd.read_csv(measured)
    F.plot_data_curve(dart[dart.train_seed == 0], "success vs data (cpu, DART data, MuJoCo)")  # training seed 0
    plt.show()
    display(dart[dart.task == "average"][["cell", "variant", "data_percent", "train_seed", "episodes", "successes",
                                          "trials", "rate", "lo", "hi", "train_s"]])
    display(pd.read_csv(measured.with_name("08_data_dart_paired.csv")))

# %% [markdown]
# ## World-model target
#
# The paper claims that dreaming future RGB latents alone (DreamVLA-like) gives a minor boost, tactile latents the
# most, and tactile + RGB the best. Here `full` dreams one of three targets (`ModelConfig.dream_target`): the
# tactile W_φ's latents (the paper's DreamTacVLA), the latents of notebook 05's RGB world model of the TPV and wrist
# frames, or both concatenated; L_W is the same squared error on whichever target. Everything else is `full`'s.

# %%
if "world_model_target" in tables:
    target = tables["world_model_target"]
    paired_t = F.write_bars_and_paired(target, data_dir(PRESET) / "ablations" / "world_model_target", "dream=tactile",
                                       "world-model target (pooled over the tasks)", FIG, "08_world_model_target")
    plt.show()
    display(target[target.task == "average"])
    display(paired_t)

# %% [markdown]
# ## World-model size
#
# The paper's commented-out size table claims that a larger tactile world model (300M → 600M → 1B) lifts USB insert
# from 61 to 78 % and pen stabilisation from 68 to 81 %. Those sizes are out of reach on a CPU. Here `full` is
# trained on three tactile ViTs of our own scale (width × depth 64 × 2, 128 × 4 = the cpu preset's, 192 × 6), each
# pretrained for its cell with notebook 05's recipe on the same data (`Cell.own_world_model`); the x-axis is the
# ViT's parameter count. Whether the paper's trend holds at these sizes is what the line shows, with its bands.

# %%
if "world_model_size" in tables:
    sizes = tables["world_model_size"]
    F.plot_size_curve(sizes).savefig(FIG / "08_world_model_size.png", dpi=120)
    plt.show()
    display(sizes[sizes.task == "average"][["cell", "world_model_params", "successes", "trials", "rate", "lo",
                                            "hi"]])

# %% [markdown]
# ## Cost of the grid
#
# Train and evaluation seconds of every cell (`cell.json`), the figures the issue asks each cell to record.

# %%
times = pd.concat([t[t.task == "average"][["cell", "variant", "episodes", "train_s", "eval_s"]].assign(grid=g)
                   for g, t in tables.items()], ignore_index=True)
times.to_csv(FIG / "08_times.csv", index=False)
print(f"{len(times)} cells, {times.train_s.sum() / 60:.1f} min training, {times.eval_s.sum() / 60:.1f} min "
      "evaluation (episode wall time summed over the processes)")
times
