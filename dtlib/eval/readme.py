"""The README's results tables, generated from the notebooks' CSVs so that the prose cannot drift (issue 18, item 2).

A generated block sits between two markers in ``README.md``::

    <!-- csv:NAME -->
    | … the table `BLOCKS[NAME]` renders from figures/<file>.csv … |
    <!-- /csv:NAME -->

`render(text, figures)` rewrites every such block from the CSVs in `figures` (the cpu preset's ``figures/``);
`stale(text, figures)` names the blocks whose text differs from what the CSVs give, which a test asserts is none.
``python -m dtlib readme [--check]`` rewrites the README in place (or only reports). A block whose CSV is missing
is left as it is and reported.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from pathlib import Path

import pandas as pd

MARK = re.compile(r"(<!-- csv:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /csv:(?P=name) -->)", re.S)


def markdown(df: pd.DataFrame) -> str:
    """A GitHub table of `df` (its index dropped), cells as given (format them before)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines) + "\n"


def _fmt(x: float, digits: int) -> str:
    return f"{x:.{digits}f}"


def _success(path: Path) -> str:
    df = pd.read_csv(path)
    return markdown(df.rename(columns={"policy": "row"}))


def _action_errors(path: Path) -> str:
    df = pd.read_csv(path)
    df = df[df.task == "all"] if "all" in set(df.task) else df
    phase = df.phase if "phase" in df else pd.Series("all steps", index=df.index)  # older tables: every step
    out = pd.DataFrame({"model": df.model, "steps": phase, "position mm / step": df.pos_mm.map(lambda v: _fmt(v, 3)),
                        "rotation ° / step": df.rot_deg.map(lambda v: _fmt(v, 3)),
                        "gripper mm": df.grip_mm.map(lambda v: _fmt(v, 2)), "episodes": df.n_episodes,
                        "samples": df.n_samples})
    return markdown(out)


def _dream_errors(path: Path) -> str:
    df = pd.read_csv(path)
    df = df[df.task == "all"] if "all" in set(df.task) else df
    out = pd.DataFrame({"model": df.model, "dream L2": df.dream_l2.map(lambda v: _fmt(v, 3)),
                        "copy L2": df.copy_l2.map(lambda v: _fmt(v, 3)),
                        "dream MSE": df.dream_mse.map(lambda v: _fmt(v, 4)),
                        "copy MSE": df.copy_mse.map(lambda v: _fmt(v, 4)),
                        "dream closer": df.dream_better_fraction.map(lambda v: f"{100 * v:.0f} %"),
                        "samples": df.n_samples})
    return markdown(out)


def _paired(path: Path) -> str:
    df = pd.read_csv(path)
    out = pd.DataFrame({"engine": df.engine, "A": df.a, "B": df.b, "paired seeds": df.n_paired,
                        "A only / B only": [f"{a} / {b}" for a, b in zip(df.a_only, df.b_only, strict=True)],
                        "p (exact McNemar)": df.p_value.map(lambda v: f"{v:.2g}"), "verdict": df.verdict})
    return markdown(out)


def _stage2_control(path: Path) -> str:
    df = pd.read_csv(path)
    tasks = [c for c in df.columns if c in ("peg_in_hole", "usb_insert", "gear_assembly", "tool_stabilization")]
    out = pd.DataFrame({"engine": df.engine, "training seed": df.train_seed, "row": df.row,
                        "successes [Wilson 95 %]": [f"{k} / {n} [{100 * lo:.1f}–{100 * hi:.1f} %]" for k, n, lo, hi
                                                    in zip(df.successes, df.trials, df.wilson_lo, df.wilson_hi,
                                                           strict=True)],
                        "per task (" + " / ".join(t.split("_")[0] for t in tasks) + ")":
                            [" / ".join(str(int(v)) for v in r) for r in df[tasks].itertuples(index=False)]})
    return markdown(out)


def _retrained(path: Path) -> str:
    """A cell retrained on another machine against its committed trials (scripts/experiments/fit_aux.py
    `retrained`; the CPU and precision columns are absent from the older stage2_control rebuild table)."""
    df = pd.read_csv(path)
    out = pd.DataFrame({"cell": df.cell, "training seed": df.train_seed,
                        "retrained on": [" / ".join(str(v) for v in r if isinstance(v, str)) or "—" for r in
                                         df.reindex(columns=["here_cpu", "here_precision"]).itertuples(index=False)],
                        "committed → retrained": [f"{a} → {b} / {n}" for a, b, n in
                                                  zip(df.committed_successes, df.here_successes, df.paired_seeds,
                                                      strict=True)],
                        "committed only / retrained only": [f"{a} / {b}" for a, b in
                                                            zip(df.reference_only, df.cell_only, strict=True)],
                        "p (exact McNemar)": df.p.map(lambda v: f"{v:.2g}")})
    return markdown(out)


def _touch_probe(path: Path) -> str:
    df = pd.read_csv(path)
    df = df[df.target.isin(["along_mm", "across_mm"])]
    piv = df.pivot_table(index=["task", "target"], columns="source", values="rmse", aggfunc="first")
    cols = [c for c in ("tactile", "wrist", "tpv") if c in piv.columns]
    out = piv[cols].map(lambda v: _fmt(v, 2)).reset_index()
    out.columns = ["task", "target", *[f"{c} RMSE mm" for c in cols]]
    return markdown(out)


def _ablations(path: Path) -> str:
    df = pd.read_csv(path)
    df = df[df.task == "average"]
    out = pd.DataFrame({"cell": df.cell, "variant": df.variant,
                        "success": [f"{100 * r:.0f} % [{100 * lo:.0f}–{100 * hi:.0f}] {n}"
                                    for r, lo, hi, n in zip(df.rate, df.lo, df.hi, df.trials, strict=True)],
                        "train s": df.train_s, "eval s": df.eval_s})
    return markdown(out)


def _data_line(path: Path) -> str:
    """A data line (`scripts/experiments/data_size.py`): per variant and share of the demonstrations, its training
    seed, episodes, pooled successes of trials with the Wilson interval, and its training seconds."""
    df = pd.read_csv(path)
    df = df[df.task == "average"].sort_values(["variant", "data_percent", "train_seed"])
    out = pd.DataFrame({"variant": df.variant, "data": df.data_percent.map(lambda v: f"{v} %"),
                        "training seed": df.train_seed, "episodes": df.episodes,
                        "success (Wilson 95 %)": [f"{k} / {n} ({100 * k / n:.1f} %, {100 * lo:.1f}–{100 * hi:.1f} %)"
                                                  for k, n, lo, hi in zip(df.successes, df.trials, df.lo, df.hi,
                                                                          strict=True)],
                        "train s": df.train_s.map(lambda v: f"{v:.0f}")})
    return markdown(out)


def _grid_dart(path: Path) -> str:
    """A bar grid on the DART recipe (`scripts/experiments/dart_grid.py`): per cell its successes per task, pooled
    with the Wilson interval, and the paired test against the reference (the ``_paired.csv`` beside `path`)."""
    from dtlib.sim.tasks import TASKS

    df = pd.read_csv(path)
    paired = pd.read_csv(path.with_name(path.stem + "_paired.csv")).set_index("cell")
    rows = []
    for cell, g in df.groupby("cell", sort=False):
        per = g.set_index("task")
        avg = per.loc["average"]
        test = (f"{paired.at[cell, 'cell_only']}–{paired.at[cell, 'reference_only']}, p = {paired.at[cell, 'p']:.2g}, "
                f"{paired.at[cell, 'verdict']}" if cell in paired.index else "")
        pooled = f"{avg.successes} / {avg.trials} ({100 * avg.lo:.1f}–{100 * avg.hi:.1f} %)"
        rows.append({"choice": avg.choice, **{t.split("_")[0]: f"{per.at[t, 'successes']} / {per.at[t, 'trials']}"
                                              for t in TASKS if t in per.index},
                     "pooled (Wilson 95 %)": pooled, "vs reference (paired)": test, "train s": f"{avg.train_s:.0f}"})
    return markdown(pd.DataFrame(rows))


def _changes(text: str) -> str:
    """A cell's changed config fields (JSON) as ``field = value, …`` ("recipe" when none)."""
    import json

    fields = json.loads(text) if isinstance(text, str) and text else {}
    return ", ".join(f"{k} = {json.dumps(v)}" for k, v in fields.items()) or "recipe"


def _correction_study(path: Path) -> str:
    """One row per cell of the correction study (`dtlib.eval.ablations.study_table`): what it changes, its data, the
    offline correction gain, successes per task and pooled with the Wilson 95 % interval, and its failure causes."""
    from dtlib.eval.stats import wilson
    from dtlib.sim.tasks import TASKS

    df = pd.read_csv(path)
    tasks = [c for c in TASKS if c in df.columns]
    pooled = []
    for k, n in zip(df.successes, df.trials, strict=True):
        lo, hi = wilson(int(k), int(n))
        pooled.append(f"{k} / {n} [{100 * lo:.0f}–{100 * hi:.0f} %]")
    experts = df["expert"] if "expert" in df else pd.Series([None] * len(df))
    data = [(f"DART {s:g} mm" if s else "exact") + (f", {e} expert" if isinstance(e, str) and e != "exact" else "")
            for s, e in zip(df.dart_sigma_mm.fillna(0.0), experts, strict=True)]
    out = pd.DataFrame({"cell": df.cell, "variant": df.variant, "changes": df.changes.map(_changes),
                        "data": data, "gain": df.correction_gain.map(lambda v: "" if pd.isna(v) else _fmt(v, 2)),
                        **{t.split("_")[0]: df[t] for t in tasks}, "pooled [Wilson 95 %]": pooled,
                        "failures": df.failures.fillna("")})
    return markdown(out)


PROBE_ROWS = (("contact_position", "tactile: contact position"), ("indentation_depth", "tactile: indentation depth"),
              ("slip_direction", "tactile: slip direction"),
              ("in_hand_offset", "tactile: in-hand offset (both gels touching)"),
              ("object_position", "RGB: object position"), ("gripper_pose", "RGB: gripper pose"))


def _probes(path: Path) -> str:
    """Ridge probes (R²) of notebook 05: pretrained (bold where the gain interval clears 0), random init, the
    episode-bootstrap gain interval, and the pixels baseline from ``05_probes_pixels.csv`` beside it."""
    df = pd.read_csv(path)
    df = df[df.probe == "ridge"].set_index("target")
    pixels_path = path.with_name("05_probes_pixels.csv")
    pixels = {}
    if pixels_path.is_file():
        px = pd.read_csv(pixels_path)
        pixels = dict(zip(px[px.metric == "r2"].target, px[px.metric == "r2"].value, strict=True))
    rows = []
    for key, label in PROBE_ROWS:
        if key not in df.index:
            continue
        r = df.loc[key]
        pre = _fmt(r.pretrained, 3)
        rows.append({"target": label, "pretrained": f"**{pre}**" if r.gain_lo > 0 else pre,
                     "random init": _fmt(r.random, 3),
                     "gain interval": f"{r.gain_lo:+.3f} … {r.gain_hi:+.3f}",
                     "pixels": _fmt(pixels[key], 3) if key in pixels else ""})
    return markdown(pd.DataFrame(rows))


def _forecast(path: Path) -> str:
    """Notebook 05's forecast error of the last hidden frame (pretraining predictor / refit on the frozen encoder /
    copy baseline), bold for the lower of the two predictors where it beats copying, per modality and horizon."""
    df = pd.read_csv(path)
    rows = []
    for h in sorted(df.horizon.unique()):
        row = {"N (control steps)": f"{h} ({int(df[df.horizon == h].horizon_steps.iloc[0])})"}
        for modality, label, digits in (("tactile", "tactile", 1), ("rgb", "RGB", 2)):
            g = df[(df.horizon == h) & (df.modality == modality)].set_index("predictor")
            if g.empty:
                continue
            pre, fro = g.loc["pretraining", "pred_error"], g.loc["frozen", "pred_error"]
            copy = g.copy_error.iloc[0]
            cells = [_fmt(pre, digits), _fmt(fro, digits)]
            best = 0 if pre <= fro else 1
            if min(pre, fro) < copy:
                cells[best] = f"**{cells[best]}**"
            row[f"{label}: pretraining / frozen / copy"] = " / ".join([*cells, _fmt(copy, digits)])
        rows.append(row)
    return markdown(pd.DataFrame(rows))


# name → (CSV file in the figures folder, renderer)
THROUGHPUT = (  # (bench, metric, what it measures, the issues' target) of the README's speed table
    ("generate", "mujoco_steps_per_s_per_core", "MuJoCo generation, synchronized steps/s per core, all in", "≥ 200"),
    ("generate", "mujoco_steps_per_s_per_core_without_tactile_rgb", "… without the tactile RGB", ""),
    ("generate", "pybullet_steps_per_s_per_core", "PyBullet generation, steps/s per core, all in", ""),
    ("train", "stage1_samples_per_s", "Stage-1 training, samples/s (`full`, cached tokens)", ""),
    ("train", "stage1_train_over_forward_ratio", "… a training step over a forward pass", ""),
    ("train", "stage2_samples_per_s", "Stage-2 training, samples/s", ""),
    ("train", "stage1_fp32_over_bf16_step_ratio", "Stage-1 step, float32 over bfloat16 autocast (`precision`)", ""),
    ("train", "stage2_fp32_over_bf16_step_ratio", "… the same for Stage 2", ""),
    ("train_variants", "five_variants_min", "The five variants trained end to end (`ensure_policies`' layout), min",
     "≤ 25"),
    ("evaluate", "full_chunk_mujoco_w2_envs4_episodes_per_min_at_expert_length",
     "closed loop, `full` (TDA every query), MuJoCo, chunks, 2 processes × 4 episodes batched, episodes/min "
     "at the expert's episode length", "≥ 60"),
    ("evaluate", "full_chunk_pybullet_w2_envs4_episodes_per_min_at_expert_length", "… the same on PyBullet", "≥ 20"),
    ("evaluate", "full_chunk_mujoco_envs4_episodes_per_min_at_expert_length",
     "… MuJoCo, chunks, 1 process × 4 episodes batched", ""),
    ("evaluate", "full_chunk_pybullet_envs4_episodes_per_min_at_expert_length", "… the same on PyBullet", ""),
    ("evaluate", "full_mujoco_w2_episodes_per_min_at_expert_length",
     "… MuJoCo, temporal ensembling (a query every step), 2 processes", ""),
    ("evaluate", "full_mujoco_share_policy", "… share of a MuJoCo trial's time in the policy (ensembling)", ""),
)


def _throughput(path: Path) -> str:
    """The bench figures of `THROUGHPUT` that `dtlib.core.throughput` recorded, with their run's date and load."""
    from dtlib.core.throughput import read

    df = read(path).set_index(["bench", "metric"])
    rows = []
    for bench, metric, what, target in THROUGHPUT:
        if (bench, metric) in df.index:
            r = df.loc[(bench, metric)]
            rows.append({"figure": what, "value": f"{float(r['value']):.3g}", "target": target or "—",
                         "script": f"`bench/{bench}.py`", "run": f"{r['date']}, load {float(r['load_1min']):.1f}"})
    return markdown(pd.DataFrame(rows, columns=["figure", "value", "target", "script", "run"]))


def _training(path: Path) -> str:
    """Notebook 06's runs (`offline.loss_curves`): per variant and stage its steps, logged wall time and the
    held-out ℓ1 of the validation `best` kept (the lowest total loss); and the sum of the wall times."""
    df = pd.read_csv(path)
    rows, total = [], 0.0
    for (run, stage), g in df.groupby(["run", "stage"], sort=False):
        val = g[g["split"] == "val"]
        best = val.loc[val["loss"].idxmin()] if len(val) else None
        wall = float(g["wall_s"].max())
        total += wall
        rows.append({"variant": f"`{run}`", "stage": int(stage), "steps": int(g["step"].max()),
                     "wall time": f"{wall:.0f} s",
                     "validation ℓ1 (best)": "—" if best is None else _fmt(float(best["l1"]), 3)})
    rows.append({"variant": "**the five**", "stage": "", "steps": "", "wall time": f"**{total / 60:.1f} min**",
                 "validation ℓ1 (best)": ""})
    return markdown(pd.DataFrame(rows))


def _reproduce(path: Path) -> str:
    """`make reproduce`'s stages (`dtlib.notebooks`' log): each notebook's latest run that executed (not skipped),
    its wall time and date, and their sum."""
    df = pd.read_csv(path)
    ran = df[df["status"] == "ran"].sort_values("started").groupby("notebook").tail(1).sort_values("notebook")
    rows = [{"stage": Path(n).stem, "wall time": f"{w / 60:.1f} min ({w:.0f} s)", "run": str(d)[:10]}
            for n, w, d in zip(ran["notebook"], ran["wall_s"], ran["started"], strict=True)]
    total = float(ran["wall_s"].sum())
    rows.append({"stage": "**sum**", "wall time": f"**{total / 60:.1f} min**", "run": ""})
    return markdown(pd.DataFrame(rows, columns=["stage", "wall time", "run"]))


BLOCKS: dict[str, tuple[str, Callable[[Path], str]]] = {
    "touch_probe": ("02_touch_probe.csv", _touch_probe),
    "probes": ("05_probe_gains.csv", _probes),
    "forecast": ("05_forecast.csv", _forecast),
    "training": ("06_loss_curves.csv", _training),
    "action_errors": ("06_action_errors.csv", _action_errors),
    "dream_errors": ("06_dream_errors.csv", _dream_errors),
    "table_mujoco": ("07_table_mujoco.csv", _success),
    "table_pybullet": ("07_table_pybullet.csv", _success),
    "paired": ("07_paired.csv", _paired),
    "main_mujoco": ("07_main_mujoco.csv", _success),  # scripts/experiments/main_tables.py: the best recipe's tables
    "main_pybullet": ("07_main_pybullet.csv", _success),
    "main_paired": ("07_main_paired.csv", _paired),
    "stage2_control": ("07_stage2_control.csv", _stage2_control),  # scripts/experiments/stage2_control.py
    "stage2_control_paired": ("07_stage2_control_paired.csv", _paired),
    "stage2_control_rebuild": ("07_stage2_control_rebuild.csv", _retrained),
    "fit_aux_retrained": ("07_fit_aux_retrained.csv", _retrained),  # fit_aux.py --retrained
    "correction_study": ("07_correction_study.csv", _correction_study),
    "correction_study_pybullet": ("07_correction_study_pybullet.csv", _correction_study),
    "ablations_design": ("08_design.csv", _ablations),
    "data_line_dart": ("08_data_dart.csv", _data_line),
    "design_dart": ("08_design_dart.csv", _grid_dart),
    "throughput": ("throughput.csv", _throughput),
    "reproduce": ("reproduce.csv", _reproduce),
}


def block(name: str, figures: str | Path) -> str | None:
    """The generated text of block `name` from `figures` (None when its CSV is missing)."""
    if name not in BLOCKS:
        raise ValueError(f"README block must be one of {tuple(BLOCKS)}, got {name!r}")
    file, fn = BLOCKS[name]
    path = Path(figures) / file
    return fn(path) if path.is_file() else None


def render(text: str, figures: str | Path) -> tuple[str, list[str]]:
    """`text` with every marked block regenerated; also the names left as they were (their CSV is missing)."""
    missing: list[str] = []

    def sub(m: re.Match) -> str:
        new = block(m["name"], figures)
        if new is None:
            missing.append(m["name"])
            return m[0]
        return m[1] + new + m[4]
    return MARK.sub(sub, text), missing


def stale(text: str, figures: str | Path) -> list[str]:
    """The marked blocks of `text` whose content differs from what the CSVs give."""
    return [m["name"] for m in MARK.finditer(text) if (new := block(m["name"], figures)) is not None
            and m["body"] != new]


def _cmd_readme(args: argparse.Namespace) -> int:
    from dtlib.core.io import write_text_atomic
    from dtlib.core.paths import figures_dir

    readme = Path(args.readme)
    text = readme.read_text()
    figures = Path(args.figures) if args.figures else figures_dir("cpu")
    names = [m["name"] for m in MARK.finditer(text)]
    if args.check:
        bad = stale(text, figures)
        print(f"{len(names)} generated blocks; out of date: {bad or 'none'}")
        return 1 if bad else 0
    new, missing = render(text, figures)
    if new != text:
        write_text_atomic(readme, new)
    print(f"rewrote {len(names) - len(missing)} blocks of {readme}" + (f"; no CSV for {missing}" if missing else ""))
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("readme", help="rewrite the README's results tables from figures/*.csv",
                              description=__doc__.splitlines()[0])
    p.add_argument("--readme", default="README.md")
    p.add_argument("--figures", default=None, help="folder of the CSVs (default: the cpu preset's figures/)")
    p.add_argument("--check", action="store_true", help="only report the blocks that are out of date (exit 1)")
    p.set_defaults(func=_cmd_readme)
