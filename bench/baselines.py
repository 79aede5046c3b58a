"""The external baselines' cost beside ACT's on the cpu preset (issue 16): parameters, training step, control step.

- parameters: trainable (what the optimiser updates) and in all (with the frozen trunks and the language model
  excluded: those are shared by every row);
- a training step: `compute_loss` + backward + AdamW on a synthetic cached batch of `TrainConfig.batch_size`
  (`bench/train.py`'s batch);
- a control step: one policy query on one real observation (the MuJoCo twin rendered at a peg episode's first
  step), images through the frozen trunks as at deployment: ACT one decoder pass; Diffusion Policy with DDIM at
  10 and 100 steps; the flow head with its Euler steps. Ratios are to ACT's. Figures are the minimum over repeats.

    .venv/bin/python bench/baselines.py [--threads 1] [--repeats 5]
"""

from __future__ import annotations

import argparse

import torch
from train import best_ms, cached_batch

from dtlib.core.config import get_preset
from dtlib.data.dataset import EpisodeDataset
from dtlib.policies import Normalizer, make_policy
from dtlib.train.policy import make_optimizer


def observation(preset):
    from dtlib.eval.closed_loop import _Episode, get_backend
    from dtlib.eval.evaluate import eval_seeds

    expert = make_policy("expert", preset.name)
    ep = _Episode(expert, "peg_in_hole", eval_seeds(0, "peg_in_hole", 1)[0], preset, "mujoco",
                  get_backend("mujoco", preset), False, True)
    return ep.observe()


def query_ms(policy, obs, repeats: int, steps: int | None = None) -> float:
    """One control-step query of `policy` on `obs` (images through the frozen trunks), milliseconds."""
    model = policy.model

    def run():
        policy.reset()
        batch = policy.observation_batch(obs)
        model.eval()
        with torch.no_grad():
            if policy.name in ("diffusion", "flow"):
                model.act(batch, noise=policy._noise([policy]), steps=steps)
            else:
                model.act(batch, dream=policy.dreams)
    return best_ms(run, repeats, warmup=1)


def measure(name: str, preset, stats, obs, repeats: int) -> dict[str, float]:
    policy = make_policy(name, preset.name, inference="chunk")
    policy.normalizer = Normalizer(stats)
    model = policy.model
    frozen = policy.frozen_prefixes()
    row = {"trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
           "stored": sum(v.numel() for k, v in model.state_dict().items() if not k.startswith(frozen))}
    batch = cached_batch(policy, preset, preset.train.batch_size)
    opt = make_optimizer(policy, preset.train)

    def train_step():
        terms = policy.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
    row["train_ms"] = best_ms(train_step, repeats)
    row["control_ms"] = query_ms(policy, obs, repeats)
    if name == "diffusion":
        row["control_ms_ddim100"] = query_ms(policy, obs, max(2, repeats // 2), steps=100)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--preset", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    preset = get_preset(args.preset)
    data = f"data/{preset.name}/hybrid.txt"
    try:
        stats = EpisodeDataset(data, preset, split="train").stats
    except (ValueError, OSError) as err:
        raise SystemExit(f"bench/baselines.py needs the dataset {data} for the normaliser: {err}") from err
    obs = observation(preset)
    rows = {name: measure(name, preset, stats, obs, args.repeats) for name in ("act", "diffusion", "flow")}
    act = rows["act"]
    print(f"preset {preset.name}, {args.threads} thread(s), chunk {preset.model.chunk}, "
          f"batch {preset.train.batch_size}")
    print(f"{'policy':<12} {'trainable':>10} {'stored':>10} {'train ms':>9} {'xACT':>6} {'control ms':>11} {'xACT':>6}")
    for name, r in rows.items():
        print(f"{name:<12} {r['trainable']:>10,} {r['stored']:>10,} {r['train_ms']:>9.1f} "
              f"{r['train_ms'] / act['train_ms']:>6.2f} {r['control_ms']:>11.2f} "
              f"{r['control_ms'] / act['control_ms']:>6.2f}")
    d = rows["diffusion"]
    print(f"diffusion, DDIM {preset.baselines.dp_inference_steps} steps: {d['control_ms']:.1f} ms; DDIM 100 steps: "
          f"{d['control_ms_ddim100']:.1f} ms ({d['control_ms_ddim100'] / act['control_ms']:.1f}x ACT)")
    print(f"flow, {preset.baselines.flow_steps} Euler steps: {rows['flow']['control_ms']:.1f} ms")


if __name__ == "__main__":
    main()
