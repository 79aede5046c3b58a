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
# # 07 · Closed-loop evaluation in both twins (§4.2, Table isaacsim_results, Table main_results, App. E)
#
# The paper's main claim is a ranking of closed-loop success rates: full DreamTacVLA > its ablations > ACT + tactile
# > vision-only baselines, in simulation (Table isaacsim_results) and on the real robot (Table main_results). Here
# **MuJoCo plays the simulator and the PyBullet twin plays the real robot** (notebook 03).
#
# The protocol (`python -m dtlib evaluate`, `dtlib.eval.evaluate`):
#
# * **Seeds.** Every policy runs the same evaluation seeds, `eval_seed(0, task, i)`. Bit 31 is set in each of them,
#   so none can be a training episode's seed.
# * **Success.** The geometric test that labels the demonstrations (`dtlib.sim.tasks.success_window`), over the
#   same final window.
# * **Failures.** Every failed trial gets one cause: timeout, unreachable (IK), dropped, jammed, misaligned, tool
#   fell, or a non-finite action.
# * **Inference.** Chunk execution runs a whole H-step chunk per query. ACT's temporal ensembling queries the
#   policy at every step and averages the overlapping chunks. `dream_only` and `full` run Think–Dream–Act at
#   every query.
# * **Statistics.** Every rate comes with its trial count and a Wilson 95 % interval. "A beats B" needs an exact
#   McNemar test on the paired seeds.
#
# Several episodes run side by side per process (`ENVS`), and the learned policy's queries are batched into one
# pass per control step (`dtlib.eval.closed_loop.run_trials`).

# %% tags=["parameters"]
PRESET = "cpu"
TRIALS_MUJOCO = 50  # trials per task per row in MuJoCo (the minimum on cpu)
TRIALS_PYBULLET = 25  # trials per task per row on the PyBullet twin
TRIALS_ENSEMBLE = 10  # MuJoCo trials per task of act and full with temporal ensembling (the other inference mode)
ENVS = 4  # episodes side by side per process
WORKERS = 2  # trial processes (one per core)
STEPS_LONG = 15000  # Stage-1 steps of the success-vs-steps run of act (5× the recipe's 3000)
TRIALS_STEPS = 10  # MuJoCo trials per task per snapshot of that run

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch

from dtlib.core.config import get_preset
from dtlib.core.paths import data_dir, figures_dir
from dtlib.eval import evaluate as E
from dtlib.eval import offline, tables
from dtlib.eval.stats import binomial_floor
from dtlib.eval.steps import ensure_snapshot_run, success_vs_steps
from dtlib.figures import rollouts
from dtlib.figures.ablations import plot_success_vs_steps
from dtlib.policies import load_policy
from dtlib.policies.tda import TRAINABLE
from dtlib.sim.tasks import TASKS
from dtlib.train.policy import ensure_policies

torch.set_num_threads(1)
preset = get_preset(PRESET)
FIG = figures_dir(PRESET)
RESULTS = data_dir(PRESET) / "eval" / "results.csv"  # every trial, appended atomically; a rerun resumes
smoke = PRESET == "smoke"
tasks = list(TASKS[:2]) if smoke else list(TASKS)
trials = {"mujoco": 1 if smoke else TRIALS_MUJOCO, "pybullet": 1 if smoke else TRIALS_PYBULLET}
runs = ensure_policies(PRESET, TRAINABLE)
checkpoints = {v: offline.final_checkpoint(runs[v]) for v in TRAINABLE}
print({e: f"{n} trials per task" for e, n in trials.items()}, "tasks:", tasks)

# %% [markdown]
# ## Rolling out every row
#
# The expert is the upper bound: it reads the true poses. The five variants of notebook 06 and the two external
# baselines run with chunk execution (the inference mode the tables use, see the next section):
#
# * `diffusion` — Diffusion Policy (Chi et al. 2023): a 1-D temporal U-Net with FiLM conditioning on two
#   observation steps, ε-prediction with `diffusers`' DDPM schedule, DDIM sampling (`dtlib.policies.diffusion`);
# * `flow` — **π0-style (flow head, no VLM)**: π0's conditional flow matching on our tokens, with the frozen MiniLM
#   in place of the PaliGemma VLM that cannot be loaded offline (`dtlib.policies.flow`).
#
# Both read the same frozen, cached RGB features, data, normalisation and training budget as ACT, so a difference
# is the action head's. Each call appends to the results CSV, and a rerun skips the trials already there.
#
# Not here yet: the oracle row ("ACT given the privileged in-hand offset").

# %%
for engine in ("mujoco", "pybullet"):
    E.evaluate("expert", engine, tasks, trials=trials[engine], seed=0, out=RESULTS, preset=PRESET, progress=False,
               workers=1 if smoke else WORKERS)
    for v in TRAINABLE:
        E.evaluate(checkpoints[v], engine, tasks, trials=trials[engine], seed=0, out=RESULTS, preset=PRESET,
                   inference="chunk", envs=ENVS, workers=1 if smoke else WORKERS, progress=not smoke)
ens = 1 if smoke else TRIALS_ENSEMBLE
for v in ("act", "full"):
    E.evaluate(checkpoints[v], "mujoco", tasks, trials=ens, seed=0, out=RESULTS, preset=PRESET, inference="ensemble",
               envs=ENVS, workers=1 if smoke else WORKERS, progress=not smoke)
results = pd.DataFrame(E.read_results(RESULTS))
results = results[results.task.isin(tasks) & (results.preset == PRESET)]
summary = E.summarise(results)
summary.drop(columns=["checkpoint"]).to_csv(FIG / "07_summary.csv", index=False)
print(len(results), "trials")

# %% [markdown]
# ## The two tables
#
# Each cell reads `rate % [Wilson 95 % interval] trials`. The average is pooled over the tasks' trials.

# %%
chunk_or_scripted = summary[summary.inference.isin(["chunk", "scripted"])]
mujoco = tables.success_table(chunk_or_scripted, "mujoco")
pybullet = tables.success_table(chunk_or_scripted, "pybullet")
mujoco.to_csv(FIG / "07_table_mujoco.csv")
pybullet.to_csv(FIG / "07_table_pybullet.csv")
mujoco

# %%
pybullet

# %% [markdown]
# ## Which differences are real: exact McNemar tests on the paired seeds
#
# The paper's ordering, pair by pair, pooled over the tasks. "no evidence" means that these trials cannot tell
# the two rows apart. It does not mean that the two rows are equal.

# %%
order = ["full (chunk)", "dream_only (chunk)", "hsa_only (chunk)", "act_tactile (chunk)", "act (chunk)"]
pairs = [("expert", "full (chunk)")] + list(zip(order[:-1], order[1:], strict=True)) + [("full (chunk)", "act (chunk)")]
paired = pd.concat([tables.paired_table(results, e, pairs) for e in ("mujoco", "pybullet")], ignore_index=True)
paired.to_csv(FIG / "07_paired.csv", index=False)
paired

# %% [markdown]
# ## The binomial floor
#
# Table isaacsim_results reports ±0.2 % standard deviations at n = 100 trials per task. A success rate r measured
# on n independent trials has standard deviation √(r(1−r)/n) from the coin flips alone: the floor below which no
# honest spread can go.

# %%
floor = pd.DataFrame([{"rate": r, "n": n, "binomial_std_pct": 100 * binomial_floor(r, n)}
                      for r in (0.5, 0.8, 0.9, 0.95) for n in (25, 50, 100)])
floor.pivot(index="rate", columns="n", values="binomial_std_pct").round(1)

# %% [markdown]
# ## Per-task rates and what went wrong

# %%
for engine in ("mujoco", "pybullet"):
    fig = tables.plot_success_bars(chunk_or_scripted, engine)
    fig.savefig(FIG / f"07_success_{engine}.png", dpi=120)
fig = tables.plot_failures(chunk_or_scripted, "mujoco")
fig.savefig(FIG / "07_failures_mujoco.png", dpi=120)
fig = tables.plot_failures(chunk_or_scripted, "pybullet")
fig.savefig(FIG / "07_failures_pybullet.png", dpi=120)
plt.show()

# %% [markdown]
# ## Chunk execution against temporal ensembling
#
# LeRobot measured that ensembling with k = 0.01 took ACT from 87.6 % to 70.8 % on its sim task (lerobot PR #319).
# Our tables use chunk execution. These are the same seeds with ensembling (MuJoCo, `TRIALS_ENSEMBLE` per task),
# compared pairwise.

# %%
inference = tables.paired_table(results, "mujoco", [("act (chunk)", "act (ensemble)"),
                                                    ("full (chunk)", "full (ensemble)")])
inference.to_csv(FIG / "07_chunk_vs_ensemble.csv", index=False)
inference

# %% [markdown]
# ## Success against training steps
#
# Is it the budget? `act` with the recipe's everything but 5× the Stage-1 steps, a snapshot every fifth of the run,
# each snapshot evaluated closed loop on the same MuJoCo seeds (`dtlib.eval.steps`). The learning rate follows one
# warm-up + cosine schedule over the whole run, so a snapshot at step n is that run part-way, not a run trained
# for n steps. `full` (Stage 1 + Stage 2 with the world model) is not run here: docs/TRAINING.md §13 says why.

# %%
steps_run = ensure_snapshot_run("act", preset, data_dir(PRESET) / "hybrid.txt",
                                data_dir(PRESET) / "policies_steps" / "act", steps=4 if smoke else STEPS_LONG,
                                snapshots=2 if smoke else 5, threads=2, progress=not smoke)
by_steps = success_vs_steps(steps_run, "mujoco", tasks, trials=1 if smoke else TRIALS_STEPS, preset=preset,
                            envs=ENVS, workers=1 if smoke else WORKERS)
by_steps.to_csv(FIG / "07_success_vs_steps.csv", index=False)
fig = plot_success_vs_steps({"act": by_steps})
fig.savefig(FIG / "07_success_vs_steps.png", dpi=120)
by_steps[by_steps.task == "average"]

# %% [markdown]
# ## Videos: one success and one failure of Full and of ACT per task
#
# Each video is `run_trial(..., record=True)` on a seed whose CSV row had the wanted outcome. The policy sees TPV |
# wrist | tactile left | tactile right, side by side. A rerun goes one episode at a time, so a batched row may
# replay differently: each file is named by the outcome of the rerun itself. Where a row has no success (or no
# failure), the table says so and no video of that kind exists.

# %%
videos = []
for v in ("full", "act"):
    policy = load_policy(checkpoints[v], inference="chunk")
    for task in tasks[:1] if smoke else tasks:
        videos += rollouts.example_videos(policy, results, task, preset, FIG / "videos")  # smoke: 1 trial each
videos = pd.DataFrame(videos).astype({"seed": "Int64"})
videos.to_csv(FIG / "07_videos.csv", index=False)
videos

# %% [markdown]
# ## Reading the tables
#
# The closing cell prints, per engine, each row's pooled rate against the targets of the evaluation issue:
# ≥ 80 % pooled in MuJoCo and ≥ 60 % on PyBullet for the full model. A row far below its target is a bug to
# diagnose before it is a result. docs/TRAINING.md records what we found.

# %%
pooled = chunk_or_scripted[chunk_or_scripted.task == "all"]
for r in pooled.itertuples():
    print(f"{r.engine:8s} {r.policy:12s} {r.inference:9s} {r.successes:3d}/{r.trials:<3d} = {100 * r.rate:5.1f} % "
          f"[{100 * r.ci_low:.1f}, {100 * r.ci_high:.1f}]")
np.round(pooled.rate.to_numpy(), 3)
