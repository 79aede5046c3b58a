"""Text summaries of a run, printed from its result tables so prose cannot drift from the numbers.

`world_model_summary` states what notebook 05 measured (§3.1.3, App. D): the recipe, the ridge / attentive /
fine-tuned probe gains over random init with their episode-bootstrap intervals, the forecast error relative to
the copy baseline, and the drift of the teacher's tokens from its initialisation.
"""

from __future__ import annotations

import pandas as pd

from dtlib.eval.world_model import probe_gains


def _name(target: str) -> str:
    return {"in_hand_offset": "in-hand offset"}.get(target, target.replace("_", " "))


def _vs(r: pd.Series) -> str:
    return f"{r.pretrained:.3f} vs {r.random:.3f}, {r.gain_lo:+.3f}…{r.gain_hi:+.3f}, {r.unexplained_ratio:.1f}×"


def forecast_vs_copy(forecast: pd.DataFrame) -> pd.DataFrame:
    """Per (modality, predictor) and horizon: the prediction error relative to the copy baseline, minus 1
    (negative: better than "nothing changes")."""
    table = lambda v: forecast.pivot_table(index=["modality", "predictor"], columns="horizon", values=v)  # noqa: E731
    return table("pred_error") / table("copy_error") - 1


def world_model_summary(preset: str, recipe: dict, wall_s: dict[str, float], split: dict, gains: pd.DataFrame,
                        tuned: pd.DataFrame, forecast: pd.DataFrame, drift: pd.DataFrame,
                        pixels: pd.DataFrame) -> str:
    """Markdown bullet summary of notebook 05's run from its tables (`probe_gains`, the fine-tuned probe table,
    the forecast curves, the drift table, the raw-pixel probe table), the recipes per modality, the training
    wall times and the episode split."""
    pix = pixels[pixels.metric == "r2"].set_index("target")["value"]
    ridge, att = (gains.xs(p, level="probe") for p in ("ridge", "attentive"))
    ft = probe_gains(tuned).xs("finetune", level="probe").loc["slip_direction"]
    rel = forecast_vs_copy(forecast)
    fc = lambda m, p: ", ".join(f"{100 * v:+.0f} %" for v in rel.loc[(m, p)])  # noqa: E731
    ridge_text = "; ".join(f"{_name(t)} {_vs(r)}" + ("" if r.clear else " (not clear)")
                           + (f" [{pix[t]:.3f}]" if t in pix else "") for t, r in ridge.iterrows())
    return "\n".join([
        f"**This run** (preset `{preset}`): touch {recipe['tactile'].steps} steps of {recipe['tactile'].batch_size} "
        f"clips, RGB {recipe['rgb'].steps} of {recipe['rgb'].batch_size}; {len(split['files'])} episodes of both "
        f"engines read, {len(split['train'])} for training; {wall_s['tactile']:.0f} s + {wall_s['rgb']:.0f} s = "
        f"{sum(wall_s.values()):.0f} s of pretraining.", "",
        f"* **Ridge probes**: clear gains on {int(ridge.clear.sum())} of {len(ridge)} targets. {ridge_text}.",
        f"* **Attentive probes**: clear gains on {', '.join(map(_name, att.index[att.clear])) or 'no target'}; "
        f"slip direction {_vs(att.loc['slip_direction'])}.",
        f"* **Fine-tuned** on slip direction: {_vs(ft)}.",
        f"* **Forecasting** at N = {', '.join(map(str, rel.columns))}: touch, pretraining predictor "
        f"{fc('tactile', 'pretraining')}, frozen-token forecaster {fc('tactile', 'frozen')}; RGB, pretraining "
        f"{fc('rgb', 'pretraining')}, frozen {fc('rgb', 'frozen')}.",
        f"* **Drift**: linear CKA of the teacher's tokens with its initialisation "
        f"{drift.loc['cka_tokens', 'tactile']:.3f} (touch), {drift.loc['cka_tokens', 'rgb']:.3f} (RGB).",
    ])
