"""Frozen-encoder tokens computed once per frame and stored on disk (issue 6; docs/ARCHITECTURE.md §8).

The `cpu` preset cannot afford to run the RGB trunks and the tactile ViT at every training step, and
does not need to: they are frozen (App. B freezes the ResNets and the V-JEPA ViT). `build_token_cache`
runs them over every frame of a list of episode files and writes, per episode (``<stem>`` =
``<engine>__<task>__<file stem>``, `_stem`),

    <stem>.tpv_rgb.npy     (T, G, C)     float16   ResNet trunk features (before the trainable 1×1 projection)
    <stem>.wrist_rgb.npy   (T, G, C)     float16
    <stem>.tactile_rgb.npy (T, S, N, D)  float16   ViT patch tokens (before the trainable adapter)

and, for a policy that dreams RGB latents (`ModelConfig.dream_target` "rgb" or "both"),

    <stem>.rgb_world.npy   (T, 2, D)     float16   the RGB world model's mean patch token of the TPV and wrist frame

into ``data/cache/tokens/<key>/``, each file written atomically (temporary file + rename), plus
``manifest.json`` last. The key is a SHA-256 over the encoders' fingerprint (every frozen weight,
the input sizes) and the episode files (name, size, modification time), so another dataset or
another encoder checkpoint gets another folder, and an interrupted build resumes where it stopped.
An episode's tokens depend only on that episode and the encoders, so a build first takes them from any complete
sibling cache of the same encoders that holds the episode unchanged (`reusable_caches`: its own key, recomputed
from its manifest, still matches, i.e. none of its files changed name, size or modification time) as hard links:
the nested subsets of a data ablation (issue 17) encode nothing again.
`TokenCache.attach(batch, files)` adds the ``tokens/…`` keys to a batch of `dtlib.data.dataset.EpisodeDataset`
(using its ``episode`` and ``t`` entries; the future frame is ``min(t+N, T−1)`` like the dataset's).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dtlib.core.io import write_atomic, write_text_atomic
from dtlib.models.batch import CAMERAS
from dtlib.models.encoders import FULL_FRAME, torch_threads

STREAMS = (*CAMERAS, "tactile_rgb")
RGB_WORLD = "rgb_world"  # the RGB world model's latents, cached for the policies that dream them


def streams_of(policy) -> tuple[str, ...]:
    """The streams cached for `policy`: `STREAMS`, plus `RGB_WORLD` when it dreams RGB latents."""
    return (*STREAMS, RGB_WORLD) if getattr(policy, "rgb_world", None) is not None else STREAMS


def encoder_fingerprint(policy) -> str:
    """SHA-256 over the frozen encoders' weights and input sizes of an `ACTPolicy`."""
    h = hashlib.sha256()
    cfg = policy.cfg
    h.update(repr((cfg.rgb_image_hw, cfg.rgb_layers, cfg.tactile_image_hw, cfg.tactile_patch)).encode())
    crops = tuple(policy.rgb[cam].crop for cam in CAMERAS)
    if any(c != FULL_FRAME for c in crops):  # whole frames keep the fingerprints of the caches made before crops
        h.update(repr(crops).encode())
    modules = [policy.rgb[cam].trunk for cam in CAMERAS] + [policy.tactile.vit]
    if getattr(policy, "rgb_world", None) is not None:  # only then: the other caches keep their keys
        modules.append(policy.rgb_world)
    for module in modules:
        for name, t in sorted(module.state_dict().items()):
            h.update(name.encode())
            h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def dataset_fingerprint(files: Sequence[str | os.PathLike]) -> str:
    """SHA-256 over the episode files' names, sizes and modification times."""
    h = hashlib.sha256()
    for f in files:
        st = Path(f).stat()
        h.update(f"{Path(f).name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def cache_dir_for(files: Sequence[str | os.PathLike], policy, root: Path | None = None) -> Path:
    """The cache folder of (these episode files, these encoders)."""
    from dtlib.core.paths import data_root

    root = Path(root) if root is not None else data_root() / "cache" / "tokens"
    return root / cache_key(encoder_fingerprint(policy), files)


def cache_key(encoders: str, files: Sequence[str | os.PathLike]) -> str:
    """A cache folder's name: SHA-256 over the layout, the encoders' fingerprint and the files' (24 hex digits)."""
    return hashlib.sha256((CACHE_LAYOUT + encoders + dataset_fingerprint(files)).encode()).hexdigest()[:24]


CACHE_LAYOUT = "engine-task-stem"  # enters every key: caches named by task and stem alone (before it) are not reused


def _stem(path: str | os.PathLike) -> str:
    """An episode's name in the cache: engine, task and file stem (``<engine>/<task>/<stem>.h5``). The engine is
    part of it: a hybrid manifest holds ``mujoco/peg_in_hole/peg_in_hole_s0_00000.h5`` and the PyBullet episode of
    the same name (TRAINING §30: without it the PyBullet episodes were given their MuJoCo namesakes' tokens)."""
    p = Path(path)
    return f"{p.parent.parent.name}__{p.parent.name}__{p.stem}"


def reusable_caches(policy, root: Path, exclude: Path | None = None) -> dict[str, Path]:
    """Episode path (resolved) → the complete cache folder under `root` holding its tokens for
    `policy`'s encoders and streams, over the caches whose key still matches their files (module docstring)."""
    fingerprint, streams = encoder_fingerprint(policy), set(streams_of(policy))
    found: dict[str, Path] = {}
    for folder in sorted(Path(root).iterdir()) if Path(root).is_dir() else ():
        manifest = folder / "manifest.json"
        if folder == exclude or not manifest.is_file():
            continue
        try:
            m = json.loads(manifest.read_text())
            if m.get("encoders") != fingerprint or not streams <= set(m.get("streams", ())):
                continue
            key = cache_key(fingerprint, m["files"])
        except (OSError, ValueError, KeyError, TypeError):  # a file of it is gone, or a foreign manifest
            continue
        if key == folder.name:
            for f in m["files"]:
                found.setdefault(str(Path(f).resolve()), folder)
    return found


def _link_or_copy(src: Path, dst: Path) -> None:
    """`dst` as a hard link to `src` (cache files are written once, never changed), a copy across file systems."""
    import shutil

    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


@torch.no_grad()
def episode_tokens(policy, path: str | os.PathLike, batch_size: int = 32) -> dict[str, np.ndarray]:
    """Frozen features of every frame of one episode file: {stream: float16 array}."""
    from dtlib.data.episode import open_episode

    out: dict[str, list[np.ndarray]] = {s: [] for s in streams_of(policy)}
    with open_episode(path) as ep:
        T = ep.steps
        for t0 in range(0, T, batch_size):
            sl = slice(t0, min(T, t0 + batch_size))
            frames = [ep.read(f"obs/{cam}", sl) for cam in CAMERAS]
            for cam, x in zip(CAMERAS, frames, strict=True):
                out[cam].append(policy.rgb[cam].features(x, f"obs/{cam}").numpy())
            out["tactile_rgb"].append(policy.tactile.patch_tokens(ep.read("obs/tactile_rgb", sl)).numpy())
            if RGB_WORLD in out:
                out[RGB_WORLD].append(policy.rgb_world_latents(frames).numpy())
    return {k: np.concatenate(v).astype(np.float16) for k, v in out.items()}


def build_token_cache(files: Sequence[str | os.PathLike], policy, root: Path | None = None,
                      batch_size: int = 32, progress: bool = True, threads: int | None = 1) -> Path:
    """Compute (or resume) the token cache of `files` for `policy`'s frozen encoders; returns its folder.

    `threads`: torch CPU threads while encoding (see `dtlib.models.encoders.torch_threads`).
    """
    files = [Path(f) for f in files]
    if not files:
        raise ValueError("files must list at least one episode file")
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise ValueError(f"episode files not found: {missing[:3]}")
    names: dict[str, Path] = {}
    for f in files:
        if names.setdefault(_stem(f), f) != f:
            raise ValueError(f"episode files {names[_stem(f)]} and {f} would share the token cache's name "
                             f"{_stem(f)!r}: keep each episode as <engine>/<task>/<name>.h5 under distinct names")
    folder = cache_dir_for(files, policy, root)
    if (folder / "manifest.json").is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    reuse = reusable_caches(policy, folder.parent, exclude=folder)
    was_training = policy.training
    policy.eval()
    try:
        with torch_threads(threads):
            for f in tqdm(files, desc="token cache", disable=not progress):
                if all((folder / f"{_stem(f)}.{s}.npy").is_file() for s in streams_of(policy)):
                    continue
                source = reuse.get(str(f.resolve()))
                if source is not None:
                    for stream in streams_of(policy):
                        name = f"{_stem(f)}.{stream}.npy"
                        write_atomic(folder / name, lambda tmp, src=source / name: _link_or_copy(src, tmp))
                    continue
                for stream, arr in episode_tokens(policy, f, batch_size).items():
                    write_atomic(folder / f"{_stem(f)}.{stream}.npy", lambda tmp, a=arr: np.save(tmp, a), suffix=".npy")
    finally:
        policy.train(was_training)
    manifest = {"files": [str(f) for f in files], "streams": list(streams_of(policy)),
                "encoders": encoder_fingerprint(policy)}
    write_text_atomic(folder / "manifest.json", json.dumps(manifest, indent=1))
    return folder


class TokenCache:
    """Read-only view of a built cache folder (memory-mapped arrays)."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        manifest = self.folder / "manifest.json"
        if not manifest.is_file():
            raise ValueError(f"token cache {self.folder} is incomplete (no manifest.json); rebuild it")
        self.manifest = json.loads(manifest.read_text())
        self._arrays: dict[tuple[str, str], np.ndarray] = {}

    def episode(self, path: str | os.PathLike, stream: str) -> np.ndarray:
        key = (_stem(path), stream)
        if key not in self._arrays:
            f = self.folder / f"{key[0]}.{stream}.npy"
            if not f.is_file():
                raise ValueError(f"token cache {self.folder} has no {stream} tokens for episode {path}")
            self._arrays[key] = np.load(f, mmap_mode="r")
        return self._arrays[key]

    def attach(self, batch: Mapping, files: Sequence[str | os.PathLike], dream_horizon: int | None = None) -> dict:
        """A copy of `batch` with ``tokens/…`` keys for its (episode, t), images dropped."""
        eps = torch.as_tensor(batch["episode"]).tolist()
        ts = torch.as_tensor(batch["t"]).tolist()
        out = {k: v for k, v in batch.items() if k not in ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb",
                                                             "future/tactile_rgb")}
        for stream in self.manifest.get("streams", STREAMS):
            arrs = [self.episode(files[e], stream) for e in eps]
            out[f"tokens/{stream}"] = torch.from_numpy(np.stack([a[t] for a, t in zip(arrs, ts, strict=True)])
                                                       .astype(np.float32))
            if stream in ("tactile_rgb", RGB_WORLD) and dream_horizon is not None:
                fut = [a[min(t + dream_horizon, len(a) - 1)] for a, t in zip(arrs, ts, strict=True)]
                out[f"tokens/future_{stream}"] = torch.from_numpy(np.stack(fut).astype(np.float32))
        return out


def _cmd_token_cache(args) -> int:
    from dtlib.core.config import get_preset
    from dtlib.core.paths import data_dir
    from dtlib.data.episode import list_episodes
    from dtlib.models.act import ACTPolicy

    preset = get_preset(args.preset)
    folder = Path(args.data) if args.data else data_dir(preset.name) / "mujoco"
    files = list_episodes(folder)
    policy = ACTPolicy(preset.model)  # frozen encoders are seeded: every policy of a preset shares them
    out = build_token_cache(files, policy, Path(args.out) if args.out else None, args.batch_size)
    print(out)
    return 0


def add_cli(sub) -> None:
    """`python -m dtlib token-cache --preset cpu [--data FOLDER] [--out ROOT]`."""
    p = sub.add_parser("token-cache", help="cache the frozen encoders' tokens of every frame of a dataset")
    p.add_argument("--preset", default="cpu", help="preset whose encoders to run (smoke / cpu / paper)")
    p.add_argument("--data", default="", help="folder of episode files (default data/<preset>/mujoco)")
    p.add_argument("--out", default="", help="cache root (default data/cache/tokens)")
    p.add_argument("--batch-size", type=int, default=32, help="frames per encoder call")
    p.set_defaults(func=_cmd_token_cache)
