"""The README's generated results tables (dtlib.eval.readme) agree with the committed figures/*.csv."""

from pathlib import Path

import pandas as pd
import pytest

from dtlib.core.paths import figures_dir
from dtlib.eval import readme as R

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_matches_the_csvs():
    text = (ROOT / "README.md").read_text()
    names = [m["name"] for m in R.MARK.finditer(text)]
    assert {"table_mujoco", "table_pybullet", "action_errors"} <= set(names)
    assert R.stale(text, figures_dir("cpu")) == [], "run `python -m dtlib readme` after rerunning the notebooks"


def test_a_changed_csv_makes_its_block_stale_and_render_fixes_it(tmp_path):
    pd.DataFrame({"policy": ["expert", "act (chunk)"], "average": ["100 % [91–100] 40", "0 % [0–9] 40"]}).to_csv(
        tmp_path / "07_table_mujoco.csv", index=False)
    text = "intro\n<!-- csv:table_mujoco -->\n| old |\n<!-- /csv:table_mujoco -->\n<!-- csv:paired -->\nx\n" \
           "<!-- /csv:paired -->\nend\n"
    assert R.stale(text, tmp_path) == ["table_mujoco"]  # paired: no CSV here, left alone
    new, missing = R.render(text, tmp_path)
    assert missing == ["paired"] and R.stale(new, tmp_path) == []
    assert "| row | average |\n|---|---|\n| expert | 100 % [91–100] 40 |" in new
    assert new.startswith("intro\n") and new.endswith("<!-- /csv:paired -->\nend\n")
    with pytest.raises(ValueError, match="README block must be one of"):
        R.block("nope", tmp_path)
