"""A learned policy's rollout as an episode, with Think–Dream–Act's two chunks at every step (issue 18: the viewer
shows a trained policy).

`policy_episode` rolls a policy out exactly as closed-loop evaluation does (`dtlib.eval.closed_loop._Episode`: the
same observer, IK, physics, success test and failure taxonomy) and records what the episode contract
(`dtlib.data.episode.SCHEMA`) holds, the observation fields plus the executed action and the privileged poses
(for drawing the scene), so the viewer reads it like a dataset episode (`dtlib.viewer.app.load_episode`). For
`TDAPolicy` variants it also records, at every control step and from that step's observation, the chunk of the
THINK pass (H_null: ``model.act(dream=False)``) and of the ACT pass after the dream (``dream=True``): draft and
final of §3.2. Variants that do not dream record their one chunk as both; the baselines (Diffusion Policy, the
flow head) have neither pass and record none. These are extra model passes for the viewer; the policy acts on
its own queries, as in evaluation.

    python -m dtlib view --policy data/cpu/policies/full --task peg_in_hole --seed 100000

`approach_offsets` reads such a trace (or a dataset episode) for docs/TRAINING.md §9–12 and §32: how far off the
fit's axis the held object is when it first comes within a height above the fixture, the closest it comes after,
how long it rests at the fixture's face and how far the push turns it in the grasp.
`approach_study` does it over evaluation seeds:

    python -m dtlib approach --policy RUN --trials 10 --out approach.csv   # the three insertion tasks
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from dtlib.core.config import Preset
from dtlib.core.se3 import pose7, pose7_to_matrix
from dtlib.data.dataset import chunk_as_deltas
from dtlib.eval.closed_loop import _checked, _Episode
from dtlib.policies.base import Policy
from dtlib.sim.rollout import get_backend
from dtlib.sim.tasks import in_hand_offset, inv

OBS_KEYS = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/tactile_depth", "obs/tactile_shear",
            "obs/joint_pos", "obs/ee_pose", "obs/gripper", "obs/sensor_pose", "obs/box_wrist", "obs/box_tpv")


def tda_chunks(policy: Any, obs: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(draft, final) chunks (H, 7) of Δ-poses of a `TDAPolicy` for one observation (module docstring); absolute
    targets (`ModelConfig.action_targets`) come as the Δ chain from the flange pose that visits them."""
    batch = policy.observation_batch(obs)
    mode = policy.model_cfg.action_targets  # absolute targets are drawn as the Δ chain that visits them

    def deltas(chunk: np.ndarray) -> np.ndarray:
        return chunk_as_deltas(chunk, obs["obs/ee_pose"], mode)

    draft = deltas(policy.chunks_of_batch(batch, dream=False)[0])
    return draft, (deltas(policy.chunks_of_batch(batch)[0]) if policy.dreams else draft)


def policy_episode(policy: Policy, task: str, seed: int, preset: Preset | str = "cpu", engine: str = "mujoco"
                   ) -> tuple[dict[str, np.ndarray], dict[str, Any], tuple[np.ndarray, np.ndarray] | None]:
    """Roll `policy` out for one seed; returns (arrays, attrs) in the episode contract and, for a `TDAPolicy`
    that is not a baseline, the draft and final chunks of every step, each (T, H, 7) (else None;
    `dtlib.viewer.TDAChunks` takes them). attrs carry the trial's success and failure cause."""
    from dtlib.policies.tda import BASELINES, TDAPolicy

    preset = _checked(policy, task, preset)
    ep = _Episode(policy, task, seed, preset, engine, get_backend(engine, preset), record=False, render=True)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in (*OBS_KEYS, "action", "privileged/object_pose",
                                                       "privileged/in_hand_offset", "privileged/contact_force",
                                                       "privileged/command_offset")}
    drafts, finals = [], []
    traced = isinstance(policy, TDAPolicy) and policy.name not in BASELINES  # the baselines do not think or dream
    while not ep.done:
        obs = ep.observe()
        if traced:
            d, f = tda_chunks(policy, obs)
            drafts.append(d)
            finals.append(f)
        try:
            action = policy.select_action(obs)
        except ValueError as err:
            action = err
        ep.apply(action)
        if len(ep.oks) > len(rec["action"]):  # the step was executed: keep it
            for k in OBS_KEYS:
                rec[k].append(np.asarray(obs[k]))
            rec["action"].append(np.asarray(action, np.float32))
            rec["privileged/object_pose"].append(np.stack([pose7(ep._T_held), pose7(ep._T_fix)]))
            T_flange = ep.backend.flange_pose()
            rec["privileged/in_hand_offset"].append(in_hand_offset(ep.spec.variant, inv(T_flange) @ ep._T_held))
            rec["privileged/contact_force"].append(np.asarray(ep.raw["contact_force"]))
            rec["privileged/command_offset"].append(np.zeros(2))  # a policy's commands are executed as given
        elif traced:
            drafts.pop()
            finals.pop()
    trial, _ = ep.result()
    if not rec["action"]:
        raise ValueError(f"policy {policy.name!r} ended {task} seed {seed} before its first step ({trial.failure})")
    arrays = {k: np.stack(v).astype(np.uint8 if k.endswith("rgb") else np.float32) for k, v in rec.items()}
    attrs = {"task": task, "engine": engine, "seed": int(seed), "success": bool(trial.success),
             "instruction": ep.spec.variant.instruction, "preset": preset.name, "variant": ep.spec.variant.name,
             "control_hz": float(preset.sim.control_hz), "physics_dt": float(ep.backend.physics_dt),
             "policy": policy.name, "failure": trial.failure}
    return arrays, attrs, ((np.stack(drafts), np.stack(finals)) if traced else None)


def held_in_fixture(object_pose: np.ndarray) -> np.ndarray:
    """The held object's origin in the fixture's frame per step (T, 3; m), from ``privileged/object_pose``
    (T, 2, 7: held, fixture)."""
    poses = np.asarray(object_pose, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (2, 7):
        raise ValueError(f"privileged/object_pose must be (T, 2, 7) (held, fixture), got {poses.shape}")
    return np.stack([(inv(pose7_to_matrix(f)) @ pose7_to_matrix(h))[:3, 3] for h, f in poses])


FACE_BAND = 0.002  # m: the held object's origin this close to the fixture's top (above or below) is "at the face"


def approach_offsets(arrays: dict[str, np.ndarray], height: float = 0.025) -> dict[str, float]:
    """How the held object meets the fit, from an episode's ``privileged/object_pose`` (T, 2, 7: held, fixture):

    - ``at_height`` / ``closest``: its lateral distance (m) from the fixture's axis at the first step its origin is
      at most `height` (m) above the fixture's top, and the smallest from then on (NaN when it never gets that low);
    - ``face_steps``: the control steps its origin spends within `FACE_BAND` of the top. An insertion passes that
      band in a few steps; an object resting on the face beside the fit stays in it;
    - ``pivot``: with ``privileged/in_hand_offset`` (T, 3), the largest change (rad) of its tilt in the grasp
      from the first low step on: how far the push turned it between the pads (NaN without the field or a low
      step)."""
    if height <= 0:
        raise ValueError(f"height must be > 0 m, got {height}")
    rel = held_in_fixture(arrays["privileged/object_pose"])
    lateral = np.hypot(rel[:, 0], rel[:, 1])
    low = np.flatnonzero(rel[:, 2] <= height)
    face_steps = float(np.count_nonzero(np.abs(rel[:, 2]) <= FACE_BAND))
    if not len(low):
        return {"at_height": float("nan"), "closest": float("nan"), "face_steps": face_steps, "pivot": float("nan")}
    pivot = float("nan")
    if "privileged/in_hand_offset" in arrays:
        tilt = np.asarray(arrays["privileged/in_hand_offset"], np.float64)[:, 2]
        pivot = float(np.abs(tilt[low[0]:] - tilt[low[0]]).max())
    return {"at_height": float(lateral[low[0]]), "closest": float(lateral[low[0]:].min()), "face_steps": face_steps,
            "pivot": pivot}


def approach_study(policy: Policy, jobs: list[tuple[str, int]], preset: Preset | str = "cpu",
                   engine: str = "mujoco", height: float = 0.025) -> list[dict[str, Any]]:
    """`approach_offsets` (in mm) of `policy`'s rollouts for the (task, seed) `jobs`, with each trial's outcome."""
    rows = []
    for task, seed in jobs:  # the episode resets the policy
        arrays, attrs, _ = policy_episode(policy, task, seed, preset, engine)
        off = approach_offsets(arrays, height)
        rows.append({"task": task, "seed": int(seed), "success": attrs["success"], "failure": attrs["failure"],
                     "at_height_mm": 1e3 * off["at_height"], "closest_mm": 1e3 * off["closest"],
                     "face_steps": off["face_steps"], "pivot_deg": np.degrees(off["pivot"])})
    return rows


INSERTIONS = ("peg_in_hole", "usb_insert", "gear_assembly")  # the tasks with a fit's axis


def _cmd_approach(args: argparse.Namespace) -> int:
    import pandas as pd
    import torch

    from dtlib.eval.evaluate import eval_seeds, resolve_checkpoint
    from dtlib.policies import load_policy

    torch.set_num_threads(1)
    tasks = INSERTIONS if args.task == "all" else tuple(args.task.split(","))
    bad = [t for t in tasks if t not in INSERTIONS]
    if bad or args.trials < 1:
        print(f"python -m dtlib approach: error: --task must name tasks of {INSERTIONS} (or 'all') and --trials "
              f"be ≥ 1, got {args.task!r}, {args.trials}", file=sys.stderr)
        return 2
    try:
        policy = load_policy(resolve_checkpoint(args.policy), inference=args.inference)
    except ValueError as err:  # not a checkpoint: say what is expected without a traceback
        print(f"python -m dtlib approach: error: {err}", file=sys.stderr)
        return 2
    jobs = [(t, s) for t in tasks for s in eval_seeds(args.seed, t, args.trials)]
    df = pd.DataFrame(approach_study(policy, jobs, args.preset, args.engine, args.height))
    df.to_csv(args.out, index=False)
    print(df.groupby("task")[["at_height_mm", "closest_mm", "face_steps", "pivot_deg"]].describe().round(2).to_string())
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("approach", help="a policy's lateral distance from the fit's axis near the fixture")
    p.add_argument("--policy", required=True, help="a policy checkpoint folder or a training run folder")
    p.add_argument("--task", default="all", help=f"tasks of {INSERTIONS}, comma-separated, or 'all'")
    p.add_argument("--trials", type=int, default=10, help="evaluation seeds per task (those of `evaluate`)")
    p.add_argument("--seed", type=int, default=0, help="base evaluation seed")
    p.add_argument("--height", type=float, default=0.025, help="m above the fixture's top where it is read")
    p.add_argument("--engine", default="mujoco", help="mujoco or pybullet")
    p.add_argument("--preset", default="cpu", help="the checkpoint's preset")
    p.add_argument("--inference", default="chunk", help="chunk or ensemble")
    p.add_argument("--out", required=True, help="CSV of one row per trial")
    p.set_defaults(func=_cmd_approach)
