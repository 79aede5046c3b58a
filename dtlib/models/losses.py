"""Losses of DreamTacVLA as pure functions of tensors (§3.1–3.2, App. B–D).

- `info_nce` — Eq. (hsa_w_loss): ``−log exp(a·p/κ) / (exp(a·p/κ) + Σ_i exp(a·n_i/κ))`` with explicit
  negatives (masked where absent) plus, optionally, the other samples' positives (in-batch
  negatives). Computed with `logsumexp` over masked logits, so it never overflows and never divides
  by zero; vectors are L2-normalised first (cosine similarity — with κ = 0.07 raw dot products of
  unnormalised tokens would saturate).
- `hsa_loss` — App. C.4: ``L_HSA = L_HSA-W + α(t)·L_HSA-TP`` per sensor. Anchor h_τ = the sensor's
  (pooled) tactile token, positive = mean of the in-box wrist (TPV) tokens, hard negatives = every
  token of the same image outside the box, in-batch negatives = the other samples' in-box means.
  Frames whose box selects no token are masked out; an all-masked batch gives 0 (never NaN).
- `action_l1` — Eq. (action_loss): ``1/H Σ_j ‖â_j − a_j‖₁`` over the chunk steps that are not
  padding (sum over the 7 action dimensions, mean over valid steps).
- `kl_divergence` — KL(N(μ, σ²) ‖ N(0, I)) of the ACT CVAE, summed over latent dims, batch mean.
- `world_model_loss` — L_W = ‖H_dream − sg(z_τ(t+N))‖², here the mean over dimensions and batch
  (so its scale does not grow with the width of the world model's latent).
- `fit_aux_loss` — the auxiliary of docs/TRAINING.md §38 (not in the paper): the squared error of a linear head's
  read-out of the privileged fit offset, mean over its 6 features and the batch.
- `stage1_loss` / `stage2_loss` — Eq. (stage1_loss) and Alg. 1:
  ``L₁ = λ_a (L_action + β_KL·KL) + λ_HSA L_HSA``, ``L₂ = L₁ + λ_W L_W``.
"""

from __future__ import annotations

import math

import torch

_EPS = 1e-8


def _normalize(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def info_nce(anchor: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor | None, temperature: float,
             in_batch: bool = True, neg_mask: torch.Tensor | None = None, valid: torch.Tensor | None = None,
             normalize: bool = True, reduction: str = "mean") -> torch.Tensor:
    """InfoNCE of anchors (B, D) against their positives (B, D) and negatives.

    negatives: (B, K, D) per-anchor negatives or None; neg_mask: (B, K) bool, True where a negative
    exists. in_batch: add the other samples' positives as negatives. valid: (B,) bool; invalid
    samples get loss 0, are excluded from the mean and are not used as in-batch negatives.
    reduction: "mean" (over valid samples; 0 when none) or "none" (per-sample, (B,)).
    """
    if anchor.ndim != 2 or positive.shape != anchor.shape:
        raise ValueError(f"anchor and positive must both be (B, D), got {tuple(anchor.shape)}, {tuple(positive.shape)}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    b = anchor.shape[0]
    valid = torch.ones(b, dtype=torch.bool, device=anchor.device) if valid is None else valid.bool()
    if normalize:
        anchor, positive = _normalize(anchor), _normalize(positive)
    logits = [(anchor * positive).sum(-1, keepdim=True)]
    masks = [torch.ones(b, 1, dtype=torch.bool, device=anchor.device)]
    if negatives is not None:
        if negatives.ndim != 3 or negatives.shape[0] != b or negatives.shape[2] != anchor.shape[1]:
            raise ValueError(f"negatives must be (B, K, D) = ({b}, K, {anchor.shape[1]}), got {tuple(negatives.shape)}")
        neg = _normalize(negatives) if normalize else negatives
        logits.append(torch.einsum("bd,bkd->bk", anchor, neg))
        m = torch.ones(negatives.shape[:2], dtype=torch.bool) if neg_mask is None else neg_mask.bool()
        if m.shape != negatives.shape[:2]:
            raise ValueError(f"neg_mask must be (B, K) = {tuple(negatives.shape[:2])}, got {tuple(m.shape)}")
        masks.append(m)
    if in_batch and b > 1:
        sim = anchor @ positive.T
        off = ~torch.eye(b, dtype=torch.bool, device=anchor.device) & valid[None, :]
        logits.append(sim)
        masks.append(off)
    z = torch.cat(logits, dim=1) / temperature
    mask = torch.cat(masks, dim=1)
    z = z.masked_fill(~mask, float("-inf"))
    per = torch.logsumexp(z, dim=1) - z[:, 0]  # the positive (column 0) is always present
    per = torch.where(valid, per, torch.zeros_like(per))
    if reduction == "none":
        return per
    return per.sum() / valid.sum().clamp_min(1)


def masked_mean(tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of tokens (B, G, D) where mask (B, G) is True; zeros where nothing is selected."""
    m = mask.to(tokens.dtype)
    return (tokens * m[..., None]).sum(1) / m.sum(1, keepdim=True).clamp_min(1.0)


def hsa_loss(tactile: torch.Tensor, wrist_tokens: torch.Tensor, tpv_tokens: torch.Tensor,
             wrist_mask: torch.Tensor, tpv_mask: torch.Tensor, tpv_weight: torch.Tensor,
             temperature: float = 0.07, in_batch: bool = True) -> dict[str, torch.Tensor]:
    """Hierarchical Spatial Alignment loss (App. C.4); returns {"hsa", "hsa_wrist", "hsa_tpv"}.

    tactile: (B, S, D) one token per sensor; wrist_tokens / tpv_tokens: (B, G, D) one image's tokens;
    wrist_mask / tpv_mask: (B, S, G) bool tokens inside each sensor's box; tpv_weight: (B, S) α(t).
    Each term is averaged over the (sample, sensor) pairs whose box selects at least one token; the
    TPV term weights each pair by α(t).
    """
    if tactile.ndim != 3:
        raise ValueError(f"tactile must be (B, S, D), got {tuple(tactile.shape)}")
    b, s, _ = tactile.shape
    out = {}
    for name, tokens, mask, weight in (("hsa_wrist", wrist_tokens, wrist_mask, None),
                                       ("hsa_tpv", tpv_tokens, tpv_mask, tpv_weight)):
        if tokens.ndim != 3 or tokens.shape[0] != b or mask.shape != (b, s, tokens.shape[1]):
            raise ValueError(f"{name}: tokens must be (B, G, D) and mask (B, S, G), got "
                             f"{tuple(tokens.shape)} and {tuple(mask.shape)}")
        total = tactile.new_zeros(())
        count = tactile.new_zeros(())
        for k in range(s):
            m = mask[:, k].bool()
            valid = m.any(1)
            pos = masked_mean(tokens, m)
            per = info_nce(tactile[:, k], pos, tokens, temperature, in_batch=in_batch, neg_mask=~m,
                           valid=valid, reduction="none")
            w = valid.to(per.dtype) if weight is None else weight[:, k].to(per.dtype) * valid.to(per.dtype)
            total = total + (w * per).sum()
            count = count + valid.sum()
        out[name] = total / count.clamp_min(1.0)
    out["hsa"] = out["hsa_wrist"] + out["hsa_tpv"]
    return out


def action_l1(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor | None = None,
              first_weight: float = 1.0, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (action_loss): per-step ℓ1 norm over action dims, mean over non-padded steps. `first_weight` ≠ 1 weighs
    the chunk's first step that much more (a weighted mean; docs/TRAINING.md §18: the one step whose DART label
    depends on the offset); `weight` (B, H) ≥ 0 multiplies each step's weight as well (the fit phase's,
    `TrainConfig.fit_phase_weight`)."""
    if not (math.isfinite(first_weight) and first_weight > 0):
        raise ValueError(f"first_weight must be a finite number > 0, got {first_weight!r}")
    if pred.shape != target.shape or pred.ndim != 3:
        raise ValueError(f"pred and target must both be (B, H, A), got {tuple(pred.shape)}, {tuple(target.shape)}")
    step = (pred - target).abs().sum(-1)
    keep = torch.ones_like(step) if is_pad is None else (~is_pad.bool()).to(step.dtype)
    if keep.shape != step.shape:
        raise ValueError(f"is_pad must be (B, H) = {tuple(step.shape)}, got {tuple(keep.shape)}")
    if first_weight != 1.0:
        keep = keep.clone()
        keep[:, 0] *= first_weight
    if weight is not None:
        weight = torch.as_tensor(weight).to(step.dtype)
        if weight.shape != step.shape or not bool((torch.isfinite(weight) & (weight >= 0)).all()):
            raise ValueError(f"weight must be finite, ≥ 0 and (B, H) = {tuple(step.shape)}, got {tuple(weight.shape)}")
        keep = keep * weight
    return (step * keep).sum() / keep.sum().clamp_min(1.0)


def chunk_mse(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the valid (unpadded) steps of action chunks (B, H, A): the objective of the
    generative baselines' heads (ε for Diffusion Policy, the velocity for flow matching)."""
    err = (pred - target) ** 2
    valid = (~is_pad.bool()).float()[..., None].expand_as(err)
    return (err * valid).sum() / valid.sum().clamp_min(1.0)


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(μ, σ²) ‖ N(0, I)), summed over latent dims, mean over the batch (ACT's `kl_divergence`)."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()


def world_model_loss(dream: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """L_W: squared error of the dream (B, Z) to the stop-gradient target, mean over dims and valid rows."""
    if dream.shape != target.shape or dream.ndim != 2:
        raise ValueError(f"dream and target must both be (B, Z), got {tuple(dream.shape)}, {tuple(target.shape)}")
    per = (dream - target.detach()).pow(2).mean(1)
    if valid is None:
        return per.mean()
    w = valid.to(per.dtype)
    return (per * w).sum() / w.sum().clamp_min(1.0)


def fit_aux_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the fit head's read-out (B, 6) to the privileged fit offset's features (B, 6,
    `dtlib.models.batch.fit_offset`); ValueError unless both have that shape."""
    if pred.shape != target.shape or pred.ndim != 2 or pred.shape[1] != 6:
        raise ValueError(f"pred and target must both be (B, 6), got {tuple(pred.shape)}, {tuple(target.shape)}")
    return (pred.float() - target.float().to(pred.device)).pow(2).mean()


def stage1_loss(l_action: torch.Tensor, l_kl: torch.Tensor, l_hsa: torch.Tensor, train_cfg,
                kl_weight: float) -> torch.Tensor:
    """Eq. (stage1_loss): λ_a (L_action + β_KL·KL) + λ_HSA L_HSA."""
    return train_cfg.lambda_action * (l_action + kl_weight * l_kl) + train_cfg.lambda_hsa * l_hsa


def stage2_loss(l_action: torch.Tensor, l_kl: torch.Tensor, l_hsa: torch.Tensor, l_w: torch.Tensor, train_cfg,
                kl_weight: float) -> torch.Tensor:
    """Alg. 1, Stage 2: λ_a (L_action + β_KL·KL) + λ_HSA L_HSA + λ_W L_W."""
    return stage1_loss(l_action, l_kl, l_hsa, train_cfg, kl_weight) + train_cfg.lambda_w * l_w

