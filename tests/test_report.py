"""Run summaries are printed from the tables (here: the committed cpu run of notebook 05)."""

from types import SimpleNamespace

import pandas as pd

from dtlib.core.paths import ROOT
from dtlib.eval.report import forecast_vs_copy, world_model_summary

FIG = ROOT / "figures"


def test_world_model_summary_states_the_tables_numbers():
    gains = pd.read_csv(FIG / "05_probe_gains.csv", index_col=["target", "probe"])
    tuned = pd.read_csv(FIG / "05_probes_finetune.csv")
    forecast = pd.read_csv(FIG / "05_forecast.csv")
    drift = pd.read_csv(FIG / "05_drift.csv", index_col=0)
    pixels = pd.read_csv(FIG / "05_probes_pixels.csv")
    recipe = {"tactile": SimpleNamespace(steps=4800, batch_size=4), "rgb": SimpleNamespace(steps=1200, batch_size=8)}
    split = {"files": list(range(200)), "train": list(range(150))}
    text = world_model_summary("cpu", recipe, {"tactile": 419.0, "rgb": 117.0}, split, gains, tuned, forecast,
                               drift, pixels)
    slip = gains.loc[("slip_direction", "ridge")]
    assert f"slip direction {slip.pretrained:.3f} vs {slip.random:.3f}" in text
    assert f"clear gains on {int(gains.xs('ridge', level='probe').clear.sum())} of 6 targets" in text
    assert "419 s + 117 s = 536 s" in text and "touch 4800 steps of 4 clips" in text
    assert f"{drift.loc['cka_tokens', 'tactile']:.3f} (touch)" in text
    rel = forecast_vs_copy(forecast)
    row = forecast[(forecast.modality == "tactile") & (forecast.predictor == "pretraining") & (forecast.horizon == 1)]
    assert abs(rel.loc[("tactile", "pretraining"), 1] - (row.pred_error / row.copy_error - 1).item()) < 1e-12
