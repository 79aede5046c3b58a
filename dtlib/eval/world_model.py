"""What the world model learned: probes, latent forecasting vs. copy, retrieval, heatmaps (§3.1.3).

* Probes (held out by episode): frozen teacher tokens → pooled features (mean over patches +
  a coarse 2×2 average-pool grid, so position survives) → ridge regression (α picked by grouped
  cross-validation over training episodes), and V-JEPA's attentive probe on all patch tokens
  (`dtlib.eval.attentive_probe`) → R² and RMSE on held-out episodes. The same probe on the same
  architecture at random initialisation is the reference the pretrained encoder must beat; an
  episode-bootstrap interval of the R² gain (`probe_gains`) says whether it beat it by more than the
  choice of held-out episodes explains. `pixel_features` (each patch's mean colour, no encoder at all)
  shows what the probe reads off the pixels alone. `dtlib.eval.finetune_probe` (probe "finetune") trains the
  encoder itself with the head: not a frozen probe, but the ceiling of the architecture on the data.
  Per-finger targets (contact position, indentation depth, slip direction) use one finger's frame;
  per-step targets (in-hand offset; RGB: object position, gripper pose) concatenate both views.
* Drift from initialisation: linear CKA (Kornblith et al. 2019) between the pretrained and the
  random-init teacher's tokens on the same frames, the teacher's relative weight change, and the share
  of token variance that is across frames (time) rather than across patches (space). A CKA near 1
  means pretraining left the representation where it started, whatever the probes say.
* Forecasting: with the last N frames of a held-out clip hidden, the predicted latent ẑ(t+N) of the
  last frame is compared with the teacher's z(t+N), and with the "nothing changes" baseline z(t)
  (the last context frame): mean squared L2 per token and cosine similarity, per N.
* Retrieval: a predicted future frame is shown as the training frame whose teacher latent is nearest.
* Heatmaps (paper Fig. heatmap): per-patch cosine similarity of predicted vs. target latents of the
  hidden future frames, at the snapshots saved across training.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F

from dtlib.data.clips import RGB_TARGETS, TACTILE_TARGETS, Streams
from dtlib.eval.attentive_probe import AttentiveProbeConfig, attentive_probe
from dtlib.eval.finetune_probe import FinetuneProbeConfig, finetune_probe
from dtlib.eval.metrics import episode_bootstrap_gain, pooled_features, r2_score, ridge_probe
from dtlib.models.masks import future_mask
from dtlib.models.world_model import WorldModel, encode_frames, model_from_checkpoint

PER_VIEW_TARGETS = ("contact_position", "indentation_depth", "slip_direction")


def _subsample(streams: Streams, max_frames: int) -> list[np.ndarray]:
    """Per stream, indices of an evenly spaced subset so that the total is ≤ max_frames."""
    total = streams.num_frames
    every = max(1, int(np.ceil(total / max(max_frames, 1))))
    return [np.arange(0, len(f), every) for f in streams.frames]


def pixel_features(frames: np.ndarray, grid_hw: tuple[int, int] = (6, 8)) -> np.ndarray:
    """The no-encoder reference: uint8 frames (M, H, W, 3) area-averaged to `grid_hw` cells → (M, gh·gw·3).

    The default grid is the cpu tactile ViT's patch grid, so the probe sees each patch's mean colour.
    """
    import cv2

    gh, gw = grid_hw
    if len(frames) == 0:
        return np.zeros((0, gh * gw * 3))
    small = np.stack([cv2.resize(f, (gw, gh), interpolation=cv2.INTER_AREA) for f in frames])
    return small.reshape(len(frames), -1).astype(np.float64) / 255.0


Featurizer = WorldModel | Callable[[np.ndarray], np.ndarray]


def probe_dataset(model: Featurizer, streams: Streams, max_frames: int = 2000, tokens: bool = False,
                  frames: bool = False) -> dict:
    """Features and labels of an evenly spaced subset of `streams` (for `probe_table`).

    `model` is a world model (frozen teacher tokens → `pooled_features`) or any function of uint8
    frames (M, H, W, 3) → features (M, k), e.g. `pixel_features`. With `tokens`, a world model's
    patch tokens (M, n, D) are kept too (for `dtlib.eval.attentive_probe`); with `frames`, the uint8 frames
    (for `dtlib.eval.finetune_probe`).
    """
    idx = _subsample(streams, max_frames)
    out = {"idx": idx, "episode": list(streams.episode), "view": list(streams.view),
           "labels": {k: [v[i] for v, i in zip(vals, idx, strict=True)] for k, vals in streams.labels.items()}}
    if frames:
        out["frames"] = [f[i] for f, i in zip(streams.frames, idx, strict=True)]
    if isinstance(model, WorldModel):
        toks = [encode_frames(model, f[i]) for f, i in zip(streams.frames, idx, strict=True)]
        out["feats"] = [pooled_features(t, model.grid_hw) for t in toks]
        if tokens:
            out["tokens"] = toks
    else:
        out["feats"] = [np.asarray(model(f[i]), np.float64) for f, i in zip(streams.frames, idx, strict=True)]
    return out


def _design(ds: dict, target: str, key: str = "feats") -> tuple:
    """(x, y, episode) rows of `target`: x from `ds[key]` — pooled features (rows, k), with
    key="tokens" patch tokens (rows, views, n, D), with key="frames" uint8 frames (rows, views, h, w, 3);
    per-step targets join the views of an episode."""
    xs, ys, gs = [], [], []
    stacked = key in ("tokens", "frames")
    if target in PER_VIEW_TARGETS:
        for f, y, e in zip(ds[key], ds["labels"][target], ds["episode"], strict=True):
            xs.append(f[:, None] if stacked else f)
            ys.append(y)
            gs.append(np.full(len(f), e))
    else:  # one row per step: concatenate the views of the episode
        by_ep: dict[int, list[int]] = {}
        for s, e in enumerate(ds["episode"]):
            by_ep.setdefault(e, []).append(s)
        for e, ss in by_ep.items():
            ss = sorted(ss, key=lambda s: ds["view"][s])
            views = [ds[key][s] for s in ss]
            xs.append(torch.stack(views, 1) if key == "tokens" else np.stack(views, 1) if key == "frames"
                      else np.concatenate(views, axis=1))
            ys.append(ds["labels"][target][ss[0]])
            gs.append(np.full(len(xs[-1]), e))
    x = torch.cat(xs) if key == "tokens" else np.concatenate(xs)
    y, g = np.concatenate(ys), np.concatenate(gs)
    y = y.reshape(len(y), -1)
    ok = np.isfinite(y).all(1)
    return x[torch.from_numpy(ok)] if key == "tokens" else x[ok], y[ok], g[ok]


PROBES = ("ridge", "attentive", "finetune")


def probe_table(encoders: dict[str, Featurizer], train: Streams, test: Streams,
                targets: tuple[str, ...] | None = None, max_frames: int = 2000,
                probes: tuple[str, ...] = ("ridge",), reference: str | None = None,
                attentive: AttentiveProbeConfig | None = None,
                finetune: FinetuneProbeConfig | None = None) -> pd.DataFrame:
    """Rows (target, encoder, metric, value, probe, n_train, n_test) for each encoder, target and probe kind.

    `probes` ⊆ ("ridge", "attentive", "finetune"); the attentive probe (`dtlib.eval.attentive_probe`) needs
    patch tokens and the fine-tuned one (`dtlib.eval.finetune_probe`, not frozen: it trains a copy of the
    encoder) needs the network, so both run for world models only. With `reference` (an encoder name,
    e.g. "random"), every other encoder also gets rows `r2_gain_lo` / `r2_gain_hi`: the 90 %
    episode-bootstrap interval of its R² minus the reference's on the same held-out rows
    (`episode_bootstrap_gain`).
    """
    bad = set(probes) - set(PROBES)
    if bad or not probes:
        raise ValueError(f"probes must be a non-empty subset of {PROBES}, got {probes!r}")
    if reference is not None and reference not in encoders:
        raise ValueError(f"reference must name one of the encoders {list(encoders)}, got {reference!r}")
    if targets is None:
        targets = TACTILE_TARGETS if train.modality == "tactile" else RGB_TARGETS
    rows, preds = [], {}
    for name, model in encoders.items():
        net = isinstance(model, WorldModel)
        keep, tune = net and "attentive" in probes, net and "finetune" in probes
        tr = probe_dataset(model, train, max_frames, tokens=keep, frames=tune)
        te = probe_dataset(model, test, max_frames // 2, tokens=keep, frames=tune)
        for target in targets:
            xtr, ytr, gtr = _design(tr, target)
            xte, yte, gte = _design(te, target)
            if len(xtr) < 5 or len(xte) < 2:
                continue
            for kind in probes:
                if kind == "ridge":
                    pred = ridge_probe(xtr, ytr, gtr, xte, yte)["pred"]
                elif kind == "attentive" and keep:
                    pred = attentive_probe(_design(tr, target, "tokens")[0], ytr, _design(te, target, "tokens")[0],
                                           attentive or AttentiveProbeConfig())
                elif kind == "finetune" and tune:
                    pred = finetune_probe(model, _design(tr, target, "frames")[0], ytr,
                                          _design(te, target, "frames")[0], finetune or FinetuneProbeConfig())[0]
                else:
                    continue
                preds[name, target, kind] = (yte, pred, gte)
                rmse = float(np.sqrt(np.mean((yte - pred) ** 2)))
                rows += [{"target": target, "encoder": name, "probe": kind, "metric": m, "value": v,
                          "n_train": len(xtr), "n_test": len(xte)} for m, v in (("r2", r2_score(yte, pred)),
                                                                                ("rmse", rmse))]
    if reference is not None:
        for (name, target, kind), (yte, pred, gte) in list(preds.items()):
            if name == reference or (reference, target, kind) not in preds:
                continue
            lo, hi = episode_bootstrap_gain(yte, pred, preds[reference, target, kind][1], gte)
            rows += [{"target": target, "encoder": name, "probe": kind, "metric": m, "value": v, "n_train": np.nan,
                      "n_test": len(yte)} for m, v in (("r2_gain_lo", lo), ("r2_gain_hi", hi))]
    return pd.DataFrame(rows, columns=["target", "encoder", "metric", "value", "probe", "n_train", "n_test"])


def probe_gains(table: pd.DataFrame, encoder: str = "pretrained", reference: str = "random") -> pd.DataFrame:
    """Per (target, probe) of a `probe_table(..., reference=reference)`: both R², the gain, its 90 %
    episode-bootstrap interval, the ratio of unexplained variance (reference ÷ encoder) and `clear`
    (the interval excludes 0: the gain is more than the sampling of held-out episodes explains)."""
    wide = table[table.encoder.isin([encoder, reference])].pivot_table(
        index=["target", "probe"], columns=["encoder", "metric"], values="value")
    if (encoder, "r2_gain_lo") not in wide:
        raise ValueError(f"table has no gain interval of {encoder!r} vs {reference!r}: "
                         f"build it with probe_table(..., reference={reference!r})")
    out = pd.DataFrame({encoder: wide[encoder, "r2"], reference: wide[reference, "r2"]})
    out["gain"] = out[encoder] - out[reference]
    out["gain_lo"], out["gain_hi"] = wide[encoder, "r2_gain_lo"], wide[encoder, "r2_gain_hi"]
    out["unexplained_ratio"] = (1 - out[reference]) / (1 - out[encoder])
    out["clear"] = out.gain_lo > 0
    return out


def linear_cka(a: np.ndarray, b: np.ndarray) -> float:
    """Linear CKA of two feature matrices (M, p) and (M, q) over the same M samples: ‖AᵀB‖²_F / (‖AᵀA‖_F ‖BᵀB‖_F)
    after centring the columns; 1 for features equal up to rotation and scale, near 0 for unrelated ones."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or len(a) != len(b):
        raise ValueError(f"a and b must be (M, p) and (M, q) with the same M, got {a.shape} and {b.shape}")
    a, b = a - a.mean(0), b - b.mean(0)
    den = np.linalg.norm(a.T @ a) * np.linalg.norm(b.T @ b)
    return float(np.linalg.norm(a.T @ b) ** 2 / den) if den > 0 else float("nan")


@torch.no_grad()
def representation_drift(model: WorldModel, init: WorldModel, frames: np.ndarray) -> dict[str, float]:
    """How far pretraining moved the frozen teacher from its initialisation, on uint8 frames (M, H, W, 3).

    Returns `cka_tokens` (over all patch tokens), `cka_pooled` (over patch-mean tokens), `weight_change`
    (‖θ̄ − θ̄₀‖ / ‖θ̄₀‖) and `time_variance_share` of each model (variance of the patch-mean token over
    frames ÷ total token variance): `*_pretrained` and `*_random`.
    """
    z, z0 = encode_frames(model, frames), encode_frames(init, frames)
    flat = lambda t: t.reshape(-1, t.shape[-1]).numpy()  # noqa: E731
    share = lambda t: float(t.mean(1).var(0).sum() / t.reshape(-1, t.shape[-1]).var(0).sum())  # noqa: E731
    dw = sum(float((p - q).pow(2).sum()) for p, q in zip(model.teacher.parameters(), init.teacher.parameters(),
                                                           strict=True))
    w0 = sum(float(q.pow(2).sum()) for q in init.teacher.parameters())
    return {"cka_tokens": linear_cka(flat(z), flat(z0)),
            "cka_pooled": linear_cka(z.mean(1).numpy(), z0.mean(1).numpy()),
            "weight_change": float(np.sqrt(dw / w0)), "time_variance_share_pretrained": share(z),
            "time_variance_share_random": share(z0)}


def eval_clips(streams: Streams, clip_len: int, max_clips: int = 256) -> np.ndarray:
    """Evenly spaced clips (uint8 (B, T, H, W, 3)) from `streams`, deterministic."""
    starts = [(i, s) for i, f in enumerate(streams.frames) for s in range(len(f) - clip_len + 1)]
    if not starts:
        raise ValueError(f"no held-out stream is long enough for clip_len={clip_len}")
    pick = np.unique(np.linspace(0, len(starts) - 1, min(max_clips, len(starts))).round().astype(int))
    return np.stack([streams.frames[starts[j][0]][starts[j][1]:starts[j][1] + clip_len] for j in pick])


@torch.no_grad()
def forecast_curve(model: WorldModel, clips_u8: np.ndarray, horizons=None, batch: int = 32,
                   forecaster: torch.nn.Module | None = None) -> pd.DataFrame:
    """Per N: error of ẑ(t+N) vs z(t+N) and of the copy baseline z(t) (mean squared L2 per token, cosine).

    ẑ comes from the pretraining predictor (student context), or from `forecaster`, a
    `dtlib.train.latent_forecast.LatentForecaster` over the frozen teacher's tokens, when one is given.
    """
    model.eval()
    t_len = clips_u8.shape[1]
    horizons = list(horizons or range(1, t_len))
    n = model.student.num_patches
    rows = []
    for h in horizons:
        mask = future_mask(t_len, model.grid_hw, h)
        acc = {"pred_error": [], "copy_error": [], "pred_cos": [], "copy_cos": []}
        for i in range(0, len(clips_u8), batch):
            x = torch.from_numpy(clips_u8[i:i + batch]).permute(0, 1, 4, 2, 3).float() / 255
            if forecaster is None:
                z = model.targets(x, [t_len - 1 - h, t_len - 1])
                now, true = z[:, :n], z[:, n:]
                pred = model.predict(x, mask)[:, -n:]
            else:
                z = model.targets(x).reshape(len(x), t_len, n, -1)
                now, true = z[:, t_len - 1 - h], z[:, t_len - 1]
                pred = forecaster(z, h)[:, -n:]
            acc["pred_error"].append((pred - true).pow(2).sum(-1).mean(1))
            acc["copy_error"].append((now - true).pow(2).sum(-1).mean(1))
            acc["pred_cos"].append(F.cosine_similarity(pred, true, dim=-1).mean(1))
            acc["copy_cos"].append(F.cosine_similarity(now, true, dim=-1).mean(1))
        vals = {k: torch.cat(v) for k, v in acc.items()}
        rows.append({"horizon": h, **{k: float(v.mean()) for k, v in vals.items()},
                     "pred_better_fraction": float((vals["pred_error"] < vals["copy_error"]).float().mean()),
                     "n_clips": len(clips_u8)})
    return pd.DataFrame(rows)


@torch.no_grad()
def predict_future_tokens(model: WorldModel, clip_u8: np.ndarray, horizon: int) -> torch.Tensor:
    """Predicted latents of the `horizon` hidden frames of one clip (T, H, W, 3) → (horizon, n, D)."""
    model.eval()
    x = torch.from_numpy(clip_u8[None]).permute(0, 1, 4, 2, 3).float() / 255
    pred = model.predict(x, future_mask(clip_u8.shape[0], model.grid_hw, horizon))
    return pred.reshape(horizon, model.student.num_patches, -1)


def nearest(query: torch.Tensor, bank: torch.Tensor) -> np.ndarray:
    """Index into `bank` (K, n, D) of the nearest (L2 over all tokens) entry for each query (Q, n, D)."""
    return torch.cdist(query.flatten(1)[None], bank.flatten(1)[None])[0].argmin(1).numpy()


@torch.no_grad()
def similarity_maps(snapshots: list[Path], clip_u8: np.ndarray, horizon: int) -> tuple[list[int], np.ndarray]:
    """(steps, maps (S, horizon, gh, gw)): per-patch cos(ẑ, z_teacher) of the hidden frames per snapshot."""
    steps, maps = [], []
    for path in snapshots:
        model = model_from_checkpoint(path)
        x = torch.from_numpy(clip_u8[None]).permute(0, 1, 4, 2, 3).float() / 255
        t_len = clip_u8.shape[0]
        mask = future_mask(t_len, model.grid_hw, horizon)
        pred = model.predict(x, mask)
        true = model.targets(x, list(range(t_len - horizon, t_len)))
        cos = F.cosine_similarity(pred, true, dim=-1).reshape(horizon, *model.grid_hw)
        maps.append(cos.numpy())
        steps.append(int(torch.load(path, map_location="cpu", weights_only=False)["step"]))
    return steps, np.stack(maps)


@torch.no_grad()
def most_changing_clip(model: WorldModel, clips_u8: np.ndarray, horizon: int) -> int:
    """Index of the clip whose last frame's teacher latent moved most over `horizon` frames."""
    x = torch.from_numpy(clips_u8).permute(0, 1, 4, 2, 3).float() / 255
    t_len, n = clips_u8.shape[1], model.student.num_patches
    z = model.targets(x, [t_len - 1 - horizon, t_len - 1])
    return int((z[:, :n] - z[:, n:]).pow(2).sum(-1).mean(1).argmax())


def sample_frames(streams: Streams, max_frames: int = 2000) -> np.ndarray:
    """An evenly spaced subset (K ≤ max_frames, H, W, 3) of the frames of `streams`, deterministic."""
    idx = _subsample(streams, max_frames)
    return np.concatenate([f[i] for f, i in zip(streams.frames, idx, strict=True)])


def frame_bank(model: WorldModel, streams: Streams, max_frames: int = 2000) -> tuple[np.ndarray, torch.Tensor]:
    """(frames (K, H, W, 3), teacher tokens (K, n, D)) of an evenly spaced subset of `streams`."""
    frames = sample_frames(streams, max_frames)
    return frames, encode_frames(model, frames)


@torch.no_grad()
def retrieval_example(model: WorldModel, clip_u8: np.ndarray, horizon: int, bank_frames: np.ndarray,
                      bank_tokens: torch.Tensor) -> dict[str, np.ndarray]:
    """Last context frame, true future frames, and the bank frames nearest to ẑ(t+k) and to z(t)."""
    t_len = clip_u8.shape[0]
    pred = predict_future_tokens(model, clip_u8, horizon)
    x = torch.from_numpy(clip_u8[None]).permute(0, 1, 4, 2, 3).float() / 255
    now = model.targets(x, [t_len - 1 - horizon]).reshape(1, model.student.num_patches, -1)
    return {"context": clip_u8[t_len - 1 - horizon], "truth": clip_u8[t_len - horizon:],
            "retrieved": bank_frames[nearest(pred, bank_tokens)],
            "copy": bank_frames[nearest(now, bank_tokens).repeat(horizon)]}
