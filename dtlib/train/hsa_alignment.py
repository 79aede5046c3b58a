"""A short HSA-only training run and its figures (notebook 04; §3.1.1, App. C.2–C.4).

`load_frames` samples control steps of the preset's dataset (`dtlib.data.generate.ensure_dataset`, which
builds it when missing) with their sensor boxes. `synthetic_frames`, asked for by name only (the tests use
it), is a CLEARLY LABELLED synthetic stand-in from `dtlib.core.kinematics` / `dtlib.core.camera` (gel pads
painted into blank camera images with the colour their tactile image shows); `ProbeFrames.source` says
which one a set of frames is.
`train_hsa` optimises only L_HSA (App. C.4) of an `ACTPolicy` over frozen, precomputed encoder
features; `similarity_maps` gives the cosine similarity between a sensor's tapped tactile token and
every tapped image token (what HSA pulls together), and `hit_rate` the fraction of visible sensors
whose most similar token lies inside the box. The plotting helpers draw the notebook's figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import trange

from dtlib.core import kinematics as kin
from dtlib.core.camera import Box, box_to_patch_mask, sensor_box, tpv_camera, wrist_camera
from dtlib.core.paths import ROOT
from dtlib.models import losses
from dtlib.models.act import ACTPolicy
from dtlib.models.encoders import box_token_masks, torch_threads

SIDE_COLOURS = ("tab:orange", "tab:purple")


@dataclass
class ProbeFrames:
    """Frames for the probe (one control step each)."""

    source: str  # where they come from (dataset folder, or "SYNTHETIC STAND-IN ...")
    tpv: np.ndarray  # (F, H, W, 3) uint8
    wrist: np.ndarray  # (F, H, W, 3) uint8
    tactile: np.ndarray  # (F, 2, h, w, 3) uint8
    box_wrist: np.ndarray  # (F, 2, 5) float32 u0 v0 u1 v1 visibility
    box_tpv: np.ndarray  # (F, 2, 5) float32
    joint_pos: np.ndarray  # (F, 6) float32
    gripper: np.ndarray  # (F,) float32

    def __len__(self) -> int:
        return len(self.tpv)

    @property
    def image_hw(self) -> tuple[int, int]:
        return self.tpv.shape[1], self.tpv.shape[2]


def dataset_frames(files, n: int, seed: int = 0) -> ProbeFrames:
    """`n` random steps (with a visible wrist box) spread over the episode files."""
    from dtlib.data.episode import open_episode

    rng = np.random.default_rng(seed)
    keys = ("obs/tpv_rgb", "obs/wrist_rgb", "obs/tactile_rgb", "obs/box_wrist", "obs/box_tpv", "obs/joint_pos",
            "obs/gripper")
    out: dict[str, list] = {k: [] for k in keys}
    per = max(1, int(np.ceil(n / len(files))))
    for f in files:
        with open_episode(f) as ep:
            vis = ep.read("obs/box_wrist")[:, :, 4].max(1) > 0
            steps = np.flatnonzero(vis) if vis.any() else np.arange(ep.steps)
            for t in sorted(rng.choice(steps, size=min(per, len(steps)), replace=False)):
                for k in keys:
                    out[k].append(ep.read(k, int(t)))
    a = {k: np.stack(v)[:n] for k, v in out.items()}
    where = files[0].parent.parent
    where = where.relative_to(ROOT) if where.is_relative_to(ROOT) else where  # no machine paths in figures
    return ProbeFrames(f"dataset: {len(files)} episode files under {where}", a["obs/tpv_rgb"],
                       a["obs/wrist_rgb"], a["obs/tactile_rgb"], a["obs/box_wrist"], a["obs/box_tpv"],
                       a["obs/joint_pos"], a["obs/gripper"].reshape(-1))


def _paint(img: np.ndarray, camera, T: np.ndarray, colour: np.ndarray) -> None:
    import cv2

    uv, depth = camera.project(kin.sensor_surface_points(4) @ T[:3, :3].T + T[:3, 3])
    if (depth <= 0).any():
        return
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    cv2.fillConvexPoly(img, hull, [int(c) for c in colour])


def synthetic_frames(preset, n: int, seed: int = 0) -> ProbeFrames:
    """SYNTHETIC STAND-IN: random arm poses near home; each gel pad painted (in both cameras) and shown
    (as a pressed blob in its tactile image) in one random colour per frame, on textured noise."""
    rng = np.random.default_rng(seed)
    H, W = preset.sim.image_hw
    h, w = preset.sim.tactile_hw
    tpv_cam = tpv_camera(W, H)
    F = {k: [] for k in ("tpv", "wrist", "tac", "bw", "bt", "q", "g")}
    yy, xx = np.mgrid[0:h, 0:w]
    while len(F["q"]) < n:
        q = kin.NOVA2_HOME + rng.normal(0, 0.12, 6)
        opening = rng.uniform(0.01, 0.06)
        T_ee = kin.forward_kinematics(q)
        cams = (tpv_cam, wrist_camera(T_ee, W, H))
        imgs = [np.clip(rng.normal(110, 25, (H, W, 3)), 0, 255).astype(np.uint8) for _ in cams]
        tac = np.zeros((2, h, w, 3), np.uint8)
        boxes = np.zeros((2, 2, 5), np.float32)
        for s, side in enumerate(kin.SENSOR_SIDES):
            T = kin.sensor_pose(q, side, opening)
            colour = rng.integers(30, 226, 3)
            cy, cx, r = rng.uniform(0.3, 0.7) * h, rng.uniform(0.3, 0.7) * w, rng.uniform(0.1, 0.25) * h
            blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r))[..., None]
            tac[s] = np.clip(150 * (1 - blob) + blob * colour + rng.normal(0, 5, (h, w, 3)), 0, 255).astype(np.uint8)
            for c, (camera, img) in enumerate(zip(cams, imgs, strict=True)):
                box = sensor_box(camera, T, margin=2.0)
                if box is not None:
                    _paint(img, camera, T, colour)
                    boxes[c, s] = box.as_array()
        if boxes[1, :, 4].max() <= 0:
            continue  # keep frames where the wrist camera sees a pad
        F["tpv"].append(imgs[0]), F["wrist"].append(imgs[1]), F["tac"].append(tac)
        F["bt"].append(boxes[0]), F["bw"].append(boxes[1]), F["q"].append(q), F["g"].append(opening)
    a = {k: np.stack(v) for k, v in F.items()}
    return ProbeFrames("SYNTHETIC STAND-IN (dtlib.core.kinematics + dtlib.core.camera; painted pads, not a simulation)",
                       a["tpv"], a["wrist"], a["tac"], a["bw"], a["bt"], a["q"].astype(np.float32),
                       a["g"].astype(np.float32))


def load_frames(preset, n: int = 64, seed: int = 0) -> ProbeFrames:
    """Dataset frames of `preset` (the dataset is generated if missing)."""
    from dtlib.data.episode import list_episodes
    from dtlib.data.generate import ensure_dataset

    folder = ensure_dataset(preset.name)
    return dataset_frames(list_episodes(folder), n, seed)


@dataclass
class Features:
    """Frozen encoder features of the probe frames (computed once)."""

    batch: dict[str, torch.Tensor]  # cached-token batch of all frames
    wrist_mask: torch.Tensor  # (F, 2, G) bool
    tpv_mask: torch.Tensor  # (F, 2, G) bool
    alpha: torch.Tensor  # (F, 2) TPV visibility

    def subset(self, idx) -> Features:
        """The features of frames `idx` (e.g. a held-out split)."""
        idx = torch.as_tensor(idx)
        return Features({k: v[idx] for k, v in self.batch.items()}, self.wrist_mask[idx], self.tpv_mask[idx],
                        self.alpha[idx])


@torch.no_grad()
def frozen_features(policy: ACTPolicy, frames: ProbeFrames, rule: str | None = None) -> Features:
    obs = {"obs/tpv_rgb": frames.tpv, "obs/wrist_rgb": frames.wrist, "obs/tactile_rgb": frames.tactile}
    rgb, tac = policy.frozen_features(obs)
    n = len(frames)
    batch = {"tokens/tpv_rgb": rgb[0], "tokens/wrist_rgb": rgb[1], "tokens/tactile_rgb": tac,
             "obs/joint_pos": torch.as_tensor(frames.joint_pos), "obs/gripper": torch.as_tensor(frames.gripper),
             "lang_emb": torch.zeros(n, policy.lang_dim)}  # language plays no part in L_HSA
    rule = rule or policy.cfg.hsa_rule
    wm, _ = box_token_masks(frames.box_wrist, policy.grid_hw, frames.image_hw, rule)
    tm, alpha = box_token_masks(frames.box_tpv, policy.grid_hw, frames.image_hw, rule)
    return Features(batch, wm, tm, alpha)


def train_hsa(policy: ACTPolicy, feat: Features, steps: int, batch_size: int = 16, lr: float = 1e-3,
              seed: int = 0, progress: bool = True, threads: int | None = 1) -> list[float]:
    """Optimise L_HSA alone (AdamW) on the frozen features; returns the loss of every step.

    `threads`: torch CPU threads during the run (restored after; see `torch_threads`).
    """
    with torch_threads(threads):
        return _train_hsa(policy, feat, steps, batch_size, lr, seed, progress)


def _train_hsa(policy, feat, steps, batch_size, lr, seed, progress) -> list[float]:
    gen = torch.Generator().manual_seed(seed)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    n = feat.batch["obs/joint_pos"].shape[0]
    history = []
    policy.train()
    for _ in trange(steps, desc="HSA probe", disable=not progress):
        idx = torch.randperm(n, generator=gen)[: min(batch_size, n)]
        sub = feat.subset(idx)
        enc = policy.encode(sub.batch, with_actions=False)
        loss = losses.hsa_loss(enc.tap_tactile, enc.tap_wrist, enc.tap_tpv, sub.wrist_mask, sub.tpv_mask, sub.alpha,
                               policy.cfg.temperature)["hsa"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    policy.eval()
    return history


@torch.no_grad()
def evaluate(policy: ACTPolicy, feat: Features) -> dict[str, torch.Tensor]:
    """Tapped-token cosine similarities and L_HSA over all frames: sim_wrist / sim_tpv (F, 2, G), hsa."""
    policy.eval()
    enc = policy.encode(feat.batch, with_actions=False)
    tac = torch.nn.functional.normalize(enc.tap_tactile, dim=-1)
    out = {"sim_wrist": torch.einsum("fsd,fgd->fsg", tac, torch.nn.functional.normalize(enc.tap_wrist, dim=-1)),
           "sim_tpv": torch.einsum("fsd,fgd->fsg", tac, torch.nn.functional.normalize(enc.tap_tpv, dim=-1))}
    out.update(losses.hsa_loss(enc.tap_tactile, enc.tap_wrist, enc.tap_tpv, feat.wrist_mask, feat.tpv_mask,
                               feat.alpha, policy.cfg.temperature))
    return out


def hit_rate(sim: torch.Tensor, mask: torch.Tensor) -> float:
    """Fraction of (frame, sensor) with a non-empty box whose most similar token lies in the box."""
    valid = mask.any(-1)
    hits = mask.gather(-1, sim.argmax(-1, keepdim=True))[..., 0]
    return float(hits[valid].float().mean()) if valid.any() else float("nan")


def chance_rate(mask: torch.Tensor) -> float:
    """Hit rate of a random token: mean fraction of the grid inside the box."""
    valid = mask.any(-1)
    return float(mask.float().mean(-1)[valid].mean()) if valid.any() else float("nan")


# ---------------------------------------------------------------------------------------------- figures
def _box_of(row: np.ndarray) -> Box | None:
    u0, v0, u1, v1, vis = (float(x) for x in row)
    return Box(u0, v0, u1, v1, vis) if vis > 0 and u1 > u0 and v1 > v0 else None


def draw_boxes(ax, image: np.ndarray, boxes: np.ndarray, grid_hw=None, rule: str | None = None, title: str = ""):
    """An image with its sensor boxes; with `grid_hw` and `rule`, the token grid and selected tokens."""
    from matplotlib.patches import Rectangle

    H, W = image.shape[:2]
    ax.imshow(image, extent=(-0.5, W - 0.5, H - 0.5, -0.5))
    if grid_hw is not None:
        gh, gw = grid_hw
        for j in range(1, gw):
            ax.axvline(j * W / gw - 0.5, color="w", lw=0.4, alpha=0.6)
        for i in range(1, gh):
            ax.axhline(i * H / gh - 0.5, color="w", lw=0.4, alpha=0.6)
    for s, row in enumerate(boxes):
        box = _box_of(row)
        if box is None:
            continue
        ax.add_patch(Rectangle((box.u0, box.v0), box.u1 - box.u0, box.v1 - box.v0, fill=False,
                               ec=SIDE_COLOURS[s], lw=1.5))
        if grid_hw is not None and rule is not None:
            gh, gw = grid_hw
            for i, j in zip(*np.nonzero(box_to_patch_mask(box, grid_hw, (H, W), rule)), strict=True):
                ax.add_patch(Rectangle((j * W / gw - 0.5, i * H / gh - 0.5), W / gw, H / gh, color=SIDE_COLOURS[s],
                                       alpha=0.35, lw=0))
    ax.set_title(title, fontsize=8)
    ax.set_axis_off()


def plot_views(frames: ProbeFrames, i: int):
    """TPV and wrist images with the projected sensor boxes, and both tactile images, of frame `i`."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(13, 2.8))
    draw_boxes(axes[0], frames.tpv[i], frames.box_tpv[i], title="TPV (macro) + sensor boxes")
    draw_boxes(axes[1], frames.wrist[i], frames.box_wrist[i], title="wrist (local) + sensor boxes")
    for s, side in enumerate(kin.SENSOR_SIDES):
        axes[2 + s].imshow(frames.tactile[i, s])
        axes[2 + s].set_title(f"tactile {side} (micro)", fontsize=8, color=SIDE_COLOURS[s])
        axes[2 + s].set_axis_off()
    fig.suptitle(frames.source, fontsize=8)
    fig.tight_layout()
    return fig


def plot_token_rules(frames: ProbeFrames, i: int, grid_hw: tuple[int, int]):
    """Tokens each box → token rule selects (App. C.3): patch centres in the box vs floor-index interval."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(8, 4.6))
    for r, rule in enumerate(("center", "overlap")):
        draw_boxes(axes[r, 0], frames.wrist[i], frames.box_wrist[i], grid_hw, rule, f"wrist, rule '{rule}'")
        draw_boxes(axes[r, 1], frames.tpv[i], frames.box_tpv[i], grid_hw, rule, f"TPV, rule '{rule}'")
    fig.suptitle(f"token grid {grid_hw[0]}×{grid_hw[1]} — {frames.source}", fontsize=8)
    fig.tight_layout()
    return fig


def plot_heatmaps(frames: ProbeFrames, idx, before: dict, after: dict, grid_hw: tuple[int, int], sensor: int = 0,
                  offset: int = 0):
    """Rows: frames `idx`. Columns: wrist image + box, similarity before / after HSA training (one sensor).

    `before` / `after` come from `evaluate` on frames ``offset, offset+1, …`` (e.g. the held-out split).
    """
    import matplotlib.pyplot as plt

    idx = list(idx)
    fig, axes = plt.subplots(len(idx), 3, figsize=(9, 1.9 * len(idx)), squeeze=False)
    H, W = frames.image_hw
    for r, i in enumerate(idx):
        draw_boxes(axes[r, 0], frames.wrist[i], frames.box_wrist[i, sensor:sensor + 1], title=f"frame {i}")
        for c, (name, res) in enumerate((("untrained", before), ("after HSA training", after)), start=1):
            sim = res["sim_wrist"][i - offset, sensor].reshape(grid_hw).numpy()
            axes[r, c].imshow(frames.wrist[i], extent=(-0.5, W - 0.5, H - 0.5, -0.5))
            im = axes[r, c].imshow(sim, extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap="magma", alpha=0.7)
            box = _box_of(frames.box_wrist[i, sensor])
            if box is not None:
                from matplotlib.patches import Rectangle

                axes[r, c].add_patch(Rectangle((box.u0, box.v0), box.u1 - box.u0, box.v1 - box.v0, fill=False,
                                               ec="c", lw=1.2))
            axes[r, c].set_title(f"cos(h_τ, wrist token), {name}", fontsize=8)
            axes[r, c].set_axis_off()
            fig.colorbar(im, ax=axes[r, c], fraction=0.03)
    fig.suptitle(frames.source, fontsize=8)
    fig.tight_layout()
    return fig


def plot_loss(history: list[float]):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(history, lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("L_HSA (train batch)")
    ax.set_title("HSA-only training")
    fig.tight_layout()
    return fig
