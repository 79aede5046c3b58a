"""`python -m dtlib view`: serve one episode in the browser until Ctrl-C."""

from __future__ import annotations

import argparse


def _episode_source(args: argparse.Namespace):
    from dtlib.core.config import get_preset

    if args.episode is not None:
        return args.episode
    if args.synthetic:
        from dtlib.viewer.standin import synthetic_episode

        return synthetic_episode(get_preset(args.preset), steps=args.steps, seed=args.seed or 0)
    from dtlib.sim.rollout import run_expert_episode

    arrays, meta = run_expert_episode(args.task, args.seed or 0, get_preset(args.preset), engine="mujoco")
    if arrays is None:
        raise SystemExit(f"the expert failed on {args.task} seed {args.seed}: {meta.get('failure_reason')}")
    return arrays, meta


def policy_source(run: str, task: str | None, seed: int | None, engine: str):
    """(arrays, attrs) and the draft / final chunks of a trained policy's rollout (`dtlib.eval.trace`); the seed
    defaults to the task's first evaluation seed (disjoint from every training seed)."""
    from dtlib.eval.evaluate import eval_seeds
    from dtlib.eval.offline import final_checkpoint
    from dtlib.eval.trace import policy_episode
    from dtlib.policies import load_policy
    from dtlib.viewer.chunks import TDAChunks

    if task is None:
        raise ValueError("--policy needs --task T (and optionally --seed S)")
    policy = load_policy(final_checkpoint(run), inference="chunk")
    seed = eval_seeds(0, task, 1)[0] if seed is None else seed
    arrays, attrs, chunks = policy_episode(policy, task, seed, policy.config.preset, engine)
    print(f"dtlib view: {attrs['policy']} on {task} seed {seed} ({engine}): "
          f"{'success' if attrs['success'] else 'failed: ' + attrs['failure']}", flush=True)
    return (arrays, attrs), (TDAChunks(*chunks) if chunks is not None else None)


def _run(args: argparse.Namespace) -> int:
    from dtlib.viewer.app import serve_forever, start_viewer

    given = (args.episode, args.synthetic or None, args.policy)
    if sum(x is not None for x in given) > 1 or (args.task is None and all(x is None for x in given)):
        raise SystemExit("give exactly one of --episode FILE, --task T (with --seed S), --policy RUN --task T "
                         "or --synthetic")
    try:
        tda = None
        if args.policy is not None:
            source, tda = policy_source(args.policy, args.task, args.seed, args.engine)
        else:
            source = _episode_source(args)
        if args.tda_demo:
            from dtlib.viewer.app import load_episode
            from dtlib.viewer.chunks import synthetic_tda

            source = load_episode(source)
            tda = synthetic_tda(source.arrays["action"], args.chunk or 16, seed=args.seed or 0)
        handle = start_viewer(source, port=args.port, host=args.host, tda=tda, chunk=args.chunk)
    except ValueError as err:
        raise SystemExit(f"dtlib view: {err}") from err
    print("Ctrl-C to stop.", flush=True)
    serve_forever(handle, seconds=args.seconds)
    return 0


def add_cli(subparsers) -> None:
    """Register `view`."""
    from dtlib.data.episode import TASK_NAMES

    p = subparsers.add_parser("view", help="inspect an episode's scene in the browser (viser)")
    p.add_argument("--episode", help="an episode file (*.h5)")
    p.add_argument("--task", choices=TASK_NAMES, help="roll out the expert (or --policy) on this task and show it")
    p.add_argument("--seed", type=int, default=None, help="seed of the rollout (with --task)")
    p.add_argument("--synthetic", action="store_true", help="show the synthetic demo episode")
    p.add_argument("--steps", type=int, default=48, help="steps of the synthetic episode")
    p.add_argument("--preset", default="smoke", help="preset of --task / --synthetic (smoke, cpu, paper)")
    p.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: this machine only)")
    p.add_argument("--chunk", type=int, default=None, help="action-chunk length H drawn (default: the preset's)")
    p.add_argument("--tda-demo", action="store_true",
                   help="show the Think–Dream–Act layer with synthetic draft/final chunks (no policy yet)")
    p.add_argument("--policy", help="a trained policy run folder: roll it out on --task and show its chunks")
    p.add_argument("--engine", choices=("mujoco", "pybullet"), default="mujoco", help="twin of the --policy rollout")
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=_run)
