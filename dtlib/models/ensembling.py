"""Online temporal ensembling of action chunks (App. B "Inference"; Zhao et al. 2023, §3.3).

At step t the policy predicts a chunk a_t^{(t)} … a_{t+H−1}^{(t)}. The executed action averages every
prediction made for step t: ``a_t = Σ_k w_k a_t^{(k)} / Σ_k w_k`` with ``w_k = exp(−λ·k)``.
The paper indexes k by AGE ("predicted k steps ago": the newest prediction weighs most,
`order="age"`, the default); ACT's code indexes by arrival (`order="act"`: the OLDEST prediction
has weight 1, each later one exp(−λ·i)). With ACT's λ = 0.01 the two barely differ; both are here.

`TemporalEnsembler` keeps only a running numerator / denominator per future step (O(H) memory):
for "age" every stored weight decays by exp(−λ) per step (exactly the age weighting); for "act"
the i-th arrival for a step gets exp(−λ·i). It never drops a chunk row that contains an exact 0
(the original ACT's ``torch.all(actions != 0)`` filter did, docs/ARCHITECTURE.md §9), and `offline_ensemble`
is the direct average used to test it.
"""

from __future__ import annotations

import numpy as np

ORDERS = ("age", "act")


class TemporalEnsembler:
    """Feed one chunk (H, A) per control step to `step`; it returns the action to execute (A,)."""

    def __init__(self, k: float = 0.01, chunk: int = 45, action_dim: int = 7, order: str = "age"):
        if not np.isfinite(k) or k < 0:
            raise ValueError(f"k must be a finite decay ≥ 0, got {k}")
        if order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
        self.k, self.chunk, self.action_dim, self.order = float(k), int(chunk), int(action_dim), order
        self.reset()

    def reset(self) -> None:
        """Forget all stored predictions (call at the start of an episode)."""
        self.num = np.zeros((self.chunk, self.action_dim))
        self.den = np.zeros(self.chunk)
        self.count = np.zeros(self.chunk, dtype=np.int64)

    def step(self, chunk: np.ndarray) -> np.ndarray:
        a = np.asarray(chunk, dtype=np.float64)
        if a.shape != (self.chunk, self.action_dim) or not np.isfinite(a).all():
            raise ValueError(f"chunk must be a finite ({self.chunk}, {self.action_dim}) array, got {a.shape}")
        if self.order == "age":
            self.num *= np.exp(-self.k)
            self.den *= np.exp(-self.k)
            w = np.ones(self.chunk)
        else:
            w = np.exp(-self.k * self.count)
        self.num += w[:, None] * a
        self.den += w
        self.count += 1
        out = self.num[0] / self.den[0]
        # shift: slot j now refers to step t+1+j
        self.num = np.roll(self.num, -1, axis=0)
        self.den = np.roll(self.den, -1)
        self.count = np.roll(self.count, -1)
        self.num[-1], self.den[-1], self.count[-1] = 0.0, 0.0, 0
        return out


def offline_ensemble(chunks: np.ndarray, k: float = 0.01, order: str = "age") -> np.ndarray:
    """Reference: chunks (T, H, A) predicted at steps 0..T−1 → ensembled actions (T, A), directly."""
    chunks = np.asarray(chunks, dtype=np.float64)
    T, H, A = chunks.shape
    out = np.zeros((T, A))
    for t in range(T):
        starts = [s for s in range(max(0, t - H + 1), t + 1)]  # predictions made at s cover step t
        preds = np.stack([chunks[s, t - s] for s in starts])
        if order == "age":
            w = np.exp(-k * np.array([t - s for s in starts], dtype=float))
        else:
            w = np.exp(-k * np.arange(len(starts), dtype=float))
        out[t] = (w[:, None] * preds).sum(0) / w.sum()
    return out
