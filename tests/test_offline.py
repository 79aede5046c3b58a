"""dtlib.eval.offline and dtlib.train.policy.ensure_policies on the smoke preset: held-out action errors against a
direct numpy computation, the mean-trajectory baseline against a brute-force mean, dream errors against the
trainer's own forward pass, retrieval against a brute-force nearest neighbour, the training logs, bad input."""

import csv
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import fake_episode
from torch.utils.data import default_collate

from dtlib.core.config import get_preset
from dtlib.data.dataset import EpisodeDataset
from dtlib.data.episode import open_episode, write_episode
from dtlib.data.generate import ensure_dataset
from dtlib.eval import offline as O
from dtlib.policies import Normalizer, load_policy
from dtlib.train import hsa_alignment as hp
from dtlib.train.policy import ensure_policies, initial_policy

SMOKE = get_preset("smoke")
STRIDE = 3
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """`ensure_policies` in a data root of its own, on a manifest of the smoke MuJoCo episodes (the hybrid dataset
    stand-in): act, and full (which trains hsa_only's Stage 1 first)."""
    root = tmp_path_factory.mktemp("offline")
    files = sorted(Path(ensure_dataset(SMOKE, progress=False)).rglob("*.h5"))  # the repository's smoke data
    manifest = root / "smoke" / "hybrid.json"
    manifest.parent.mkdir(parents=True)
    manifest.with_suffix(".txt").write_text("".join(f"{f.resolve()}\n" for f in files))
    threads = torch.get_num_threads()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DTLIB_DATA", str(root))
        mp.setattr("dtlib.data.hybrid.ensure_hybrid", lambda preset: manifest)
        torch.set_num_threads(1)
        runs = ensure_policies(SMOKE, ["full", "act"], threads=1)
        stamps = {p: p.stat().st_mtime_ns for p in (root / "smoke" / "policies").rglob("trainer.pt")}
        again = ensure_policies(SMOKE, ["full", "act"], threads=1)  # finished: skipped, nothing rewritten
        after = {p: p.stat().st_mtime_ns for p in (root / "smoke" / "policies").rglob("trainer.pt")}
        policies = {v: load_policy(O.final_checkpoint(runs[v])) for v in runs}
        policies["hsa_only"] = load_policy(O.final_checkpoint(root / "smoke" / "policies" / "hsa_only"))
        yield {"root": root, "data": manifest.with_suffix(".txt"), "files": files, "runs": runs, "again": again,
               "stamps": (stamps, after), "policies": policies}
    torch.set_num_threads(threads)


def held_out(files, val_fraction=0.1):
    """The trainer's held-out episodes, as its validation dataset holds them."""
    return EpisodeDataset(files, SMOKE, split="val", val_fraction=val_fraction).files


def task_of(path):
    with open_episode(path) as ep:
        return ep.attrs["task"]


def raw(path, key):
    with open_episode(path) as ep:
        return np.asarray(ep.read(key), np.float64)


# ----- ensure_policies --------------------------------------------------------------------------------------
def test_ensure_policies_trains_the_cli_runs_once(env):
    root = env["root"] / "smoke"
    runs = env["runs"]
    assert list(runs) == ["full", "act"] and runs == env["again"]
    assert runs["full"] == root / "policies" / "full" and runs["act"] == root / "policies" / "act"
    assert (root / "world_model_tactile" / "encoder.pt").is_file()
    assert (root / "policies" / "hsa_only" / "stage1" / "best" / "policy.json").is_file()  # full's Stage-1 twin
    assert not (runs["full"] / "stage1").exists() and O.final_checkpoint(runs["full"]).parent.name == "stage2"
    full = env["policies"]["full"]
    assert full.stage == 2 and full.dreams and env["policies"]["act"].stage == 1
    assert full.provenance["recipe"]["init_digest"] is not None
    stamps, after = env["stamps"]
    assert stamps and stamps == after


def test_initial_policy_is_the_trainers_start(env):
    a = initial_policy("hsa_only", SMOKE, env["root"] / "smoke" / "world_model_tactile")
    b = initial_policy("hsa_only", SMOKE, env["root"] / "smoke" / "world_model_tactile")
    trained = env["policies"]["hsa_only"]
    sa, sb, st = a.model.state_dict(), b.model.state_dict(), trained.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert all(torch.equal(sa[k], st[k]) for k in sa if k.startswith("policy.tactile.vit."))  # the same W_φ
    assert any(not torch.equal(sa[k], st[k]) for k in sa if k.startswith("policy.encoder."))  # Stage 1 moved them


# ----- action errors ----------------------------------------------------------------------------------------
class _CopyModel(torch.nn.Module):
    """Predicts every chunk entry as (joint angles, gripper) of the observation: it depends on t."""

    def __init__(self, stats, chunk):
        super().__init__()
        self.stats, self.chunk = stats, chunk

    def act(self, batch, dream=True):
        x = torch.cat([batch["q"], batch["g"][:, None]], 1).double()
        return self.stats.normalize("action", x)[:, None].expand(-1, self.chunk, -1)


class HandMade:
    """A stand-in with the parts of a TDAPolicy that the offline evaluation reads."""

    name, dreams, touch, provenance = "hand_made", False, False, {}

    def __init__(self, stats, chunk):
        self.normalizer = Normalizer(stats)
        self.model = _CopyModel(stats, chunk)
        self.model_cfg = SimpleNamespace(chunk=chunk, dream_horizon=SMOKE.model.dream_horizon, action_targets="delta")
        self.config = SimpleNamespace(preset="smoke")

    def observation_batch(self, obs):
        return {"q": torch.as_tensor(obs["obs/joint_pos"])[None], "g": torch.as_tensor([float(obs["obs/gripper"])])}


def near_fit(path, near_mm):
    """Direct reference of `near_fit_steps`: held − fixture position within near_mm of its last value, before the
    first step whose commanded opening exceeds the first one's by more than 1 mm."""
    p, grip = raw(path, "privileged/object_pose"), raw(path, "action")[:, 6]
    rel = p[:, 0, :3] - p[:, 1, :3]
    release = next((t for t in range(len(grip)) if grip[t] > grip[0] + 0.001), len(grip))
    return (np.sqrt(((rel - rel[-1]) ** 2).sum(1)) <= near_mm / 1000) & (np.arange(len(grip)) < release)


def test_near_fit_steps_are_the_steps_close_to_where_the_episode_ends(env):
    path = env["files"][0]
    for near in (1.0, 20.0, 1e6):
        mask = O.near_fit_steps(path, near)
        np.testing.assert_array_equal(mask, near_fit(path, near))
        assert mask.shape == (len(raw(path, "action")),)
    releases = [f for f in env["files"] if (raw(f, "action")[:, 6] > raw(f, "action")[0, 6] + 0.001).any()]
    assert releases and all(not O.near_fit_steps(f, 1e6)[-1] for f in releases)  # the lift is left out
    for bad in (0.0, -5.0, float("nan"), "20", True):
        with pytest.raises(ValueError, match="near_mm must be a positive distance"):
            O.near_fit_steps(path, bad)


@pytest.mark.parametrize("near_mm", [None, 30.0])
def test_action_errors_match_a_direct_numpy_computation(env, near_mm):
    stats = env["policies"]["full"].normalizer.stats
    chunk = SMOKE.model.chunk
    got = O.action_errors(HandMade(stats, chunk), env["data"], "smoke", stride=STRIDE, batch_size=5, near_mm=near_mm)
    assert set(got.phase) == {O.PHASE_ALL if near_mm is None else "within 30 mm of the fit, before the release"}
    want = {}
    for path in held_out(env["files"]):
        task = task_of(path)
        a, q, g = raw(path, "action"), raw(path, "obs/joint_pos"), raw(path, "obs/gripper")
        keep = near_fit(path, near_mm) if near_mm is not None else np.ones(len(a), bool)
        for t in range(0, len(a), STRIDE):
            if not keep[t]:
                continue
            inside = keep[t:t + chunk]  # the chunk's entries inside the phase
            pred = np.concatenate([q[t], [g[t]]])
            err = np.abs(a[t:t + chunk] - pred)[inside]  # only the valid steps of the chunk, inside the phase
            for key in (task, "all"):
                w = want.setdefault(key, {"pos": [], "rot": [], "grip": [], "n": 0})
                w["pos"] += list(err[:, :3].ravel() * 1000)
                w["rot"] += list(np.degrees(err[:, 3:6]).ravel())
                w["grip"] += list(err[:, 6] * 1000)
                w["n"] += 1
    assert list(got.task) == sorted(k for k in want if k != "all") + ["all"]
    for row in got.itertuples():
        w = want[row.task]
        assert row.model == "hand_made" and row.n_samples == w["n"]
        np.testing.assert_allclose([row.pos_mm, row.rot_deg, row.grip_mm],
                                   [np.mean(w["pos"]), np.mean(w["rot"]), np.mean(w["grip"])], rtol=1e-5)
    assert got.set_index("task").loc["all", "n_episodes"] == len(held_out(env["files"]))
    if near_mm is not None:  # the baseline scores the same steps
        base = O.mean_trajectory_errors(env["data"], "smoke", stride=STRIDE, near_mm=near_mm).set_index("task")
        assert (base.n_samples == got.set_index("task").n_samples).all()
        assert got.n_samples.iloc[-1] < O.action_errors(HandMade(stats, chunk), env["data"], "smoke",
                                                        stride=STRIDE).n_samples.iloc[-1]


def test_predictions_are_the_deployment_path(env):
    """predict_chunks on a batch is predict_chunk per observation, and its dream pass is ThinkDreamAct.act's."""
    full = env["policies"]["full"]
    path = held_out(env["files"])[0]
    with open_episode(path) as ep:
        obs = [{**{k: ep.read(k, t) for k in O.OBS_KEYS}, "instruction": ep.attrs["instruction"]} for t in (0, 4, 9)]
    batch = O.observation_batch(full, obs)
    chunks = O.predict_chunks(full, batch)
    for o, c in zip(obs, chunks, strict=True):
        np.testing.assert_allclose(c, full.predict_chunk(o), rtol=1e-4, atol=1e-7)
    out = O.think_dream_act(full, batch)
    torch.testing.assert_close(out["final"], full.model.act(batch, dream=True))
    torch.testing.assert_close(out["draft"], full.model.act(batch, dream=False))


def test_blind_touch_is_the_first_tactile_frame_and_moves_only_a_policy_with_touch(env, monkeypatch):
    """`blind_touch` hands the policy the episode's first tactile frame at every step: `act`, which reads no touch,
    scores exactly as before; `full`, which does, moves."""
    seen = []
    real = O.observation_batch
    monkeypatch.setattr(O, "observation_batch", lambda policy, obs: seen.append(obs) or real(policy, obs))
    for name, moves in (("act", False), ("full", True)):
        policy = env["policies"][name]
        base = O.action_errors(policy, env["data"], "smoke", stride=STRIDE)
        seen.clear()
        blind = O.action_errors(policy, env["data"], "smoke", stride=STRIDE, blind_touch=True)
        assert set(blind.model) == {f"{policy.name} (touch at frame 0)"} and (blind.n_samples == base.n_samples).all()
        firsts = [raw(p, O.TACTILE_KEY)[0] for p in held_out(env["files"])]
        assert seen and all(any(np.array_equal(o[O.TACTILE_KEY], f) for f in firsts) for batch in seen for o in batch)
        cols = ["pos_mm", "rot_deg", "grip_mm"]
        same = np.allclose(blind[cols].to_numpy(), base[cols].to_numpy(), rtol=0, atol=0)
        assert same != moves


def test_mean_trajectory_chunk_is_the_brute_force_mean():
    rng = np.random.default_rng(0)
    train = [rng.normal(size=(n, 7)) for n in (9, 14, 20)]
    for u, chunk in ((0.0, 4), (0.37, 6), (0.9, 8), (0.99, 5)):
        got = O.mean_trajectory_chunk(train, u, chunk)
        for j in range(chunk):
            rows = [a[int(math.floor(u * len(a) + 0.5)) + j] for a in train
                    if int(math.floor(u * len(a) + 0.5)) + j < len(a)]
            want = np.mean(rows, 0) if rows else np.mean([a[-1] for a in train], 0)
            np.testing.assert_allclose(got[j], want, rtol=1e-12)


def test_mean_trajectory_chunk_on_the_absolute_clock():
    """step=t aligns every training episode at its own step t (clamped to its last step), then averages."""
    rng = np.random.default_rng(1)
    train = [rng.normal(size=(n, 7)) for n in (9, 14, 20)]
    for t, chunk in ((0, 4), (5, 6), (12, 5), (30, 3)):
        got = O.mean_trajectory_chunk(train, None, chunk, step=t)
        for j in range(chunk):
            rows = [a[min(t, len(a) - 1) + j] for a in train if min(t, len(a) - 1) + j < len(a)]
            want = np.mean(rows, 0) if rows else np.mean([a[-1] for a in train], 0)
            np.testing.assert_allclose(got[j], want, rtol=1e-12)
    with pytest.raises(ValueError, match="not both"):
        O.mean_trajectory_chunk(train, 0.5, 4, step=3)
    with pytest.raises(ValueError, match="step"):
        O.mean_trajectory_chunk(train, None, 4)


def test_mean_trajectory_errors_are_the_brute_force_baseline(tmp_path):
    files = []
    for i, (task, T) in enumerate([("peg_in_hole", 12), ("peg_in_hole", 17), ("peg_in_hole", 9), ("usb_insert", 14),
                                   ("usb_insert", 11)]):
        arrays, attrs = fake_episode(T=T, seed=100 + i, task=task)
        files.append(write_episode(tmp_path / f"{task}_{i}.h5", arrays, attrs))
    chunk = 4
    got = O.mean_trajectory_errors(files, "smoke", chunk=chunk, stride=2, val_fraction=0.34).set_index("task")
    val = held_out(files, 0.34)
    train = [f for f in files if f not in val]
    errs: dict[str, list] = {}
    for path in val:
        task = task_of(path)
        a = raw(path, "action")
        mine = [raw(f, "action") for f in train if task_of(f) == task]
        for t in range(0, len(a), 2):
            for j in range(min(chunk, len(a) - t)):
                starts = [int(math.floor(t / len(a) * len(b) + 0.5)) for b in mine]
                rows = [b[min(s, len(b) - 1) + j] for s, b in zip(starts, mine, strict=True)
                        if min(s, len(b) - 1) + j < len(b)]
                mean = np.mean(rows, 0) if rows else np.mean([b[-1] for b in mine], 0)
                errs.setdefault(task, []).append(np.abs(a[t + j] - mean))
    for task, e in errs.items():
        e = np.array(e)
        np.testing.assert_allclose(got.loc[task, ["pos_mm", "rot_deg", "grip_mm"]].to_numpy(float),
                                   [e[:, :3].mean() * 1000, np.degrees(e[:, 3:6]).mean(), e[:, 6].mean() * 1000],
                                   rtol=1e-9)
    assert set(got.model) == {O.BASELINE} and got.loc["all", "n_episodes"] == len(val)
    absolute = O.mean_trajectory_errors(files, "smoke", chunk=chunk, stride=2, val_fraction=0.34, clock="absolute")
    assert set(absolute.model) == {O.CLOCKS["absolute"]} and len(absolute) == len(got)
    with pytest.raises(ValueError, match="clock must be one of"):
        O.mean_trajectory_errors(files, "smoke", clock="wall")


# ----- the dream --------------------------------------------------------------------------------------------
def test_dream_errors_match_the_trainers_forward_pass(env):
    full = env["policies"]["full"]
    got = O.dream_errors(full, env["data"], "smoke", stride=STRIDE, batch_size=4).set_index("task")
    ds = EpisodeDataset(env["files"], SMOKE, split="val", stats=full.normalizer.stats)
    n = full.model_cfg.dream_horizon
    samples = [s for s in (ds[i] for i in range(len(ds))) if int(s["t"]) % STRIDE == 0 and not s["future/is_pad"]]
    assert len(samples) == got.loc["all", "n_samples"] and all(int(s["t"]) + n <= len(raw(ds.files[int(s["episode"])],
                                                                                          "action")) - 1
                                                                for s in samples)
    batch = default_collate(samples)
    batch = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}  # inference: latent 0
    full.model.eval()
    with torch.no_grad():
        out = full.model(batch, stage=2)  # the Stage-2 training pass: dream, and the target sg(W_φ(I(t+N)))
    d = (out.dream - out.target).double().numpy()
    c = (out.encoded.z_tau - out.target).double().numpy()
    row = got.loc["all"]
    np.testing.assert_allclose([row.dream_l2, row.copy_l2, row.dream_mse, row.copy_mse],
                               [np.linalg.norm(d, axis=1).mean(), np.linalg.norm(c, axis=1).mean(), (d ** 2).mean(),
                                (c ** 2).mean()], rtol=1e-4)
    assert 0 <= row.dream_better_fraction <= 1 and set(got.index) == {task_of(f) for f in ds.files} | {"all"}


def test_dream_trace_and_retrieval(env):
    full = env["policies"]["full"]
    path = held_out(env["files"])[0]
    trace = O.dream_trace(full, path, batch_size=7)
    T, n = len(raw(path, "action")), full.model_cfg.dream_horizon
    assert trace.dream.shape == trace.actual.shape == trace.copy.shape == (T, full.model.policy.z_dim)
    assert trace.future_is_pad.sum() == n and trace.frames.shape[0] == T
    # the latent of the real frame t+N is the copy latent (the encoder's z_τ) of step t+N
    np.testing.assert_allclose(trace.actual[:T - n], trace.copy[n:], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(trace.actual[T - n:], np.repeat(trace.copy[-1:], n, 0), rtol=1e-4, atol=1e-5)
    bank_frames, bank = O.tactile_bank(full, env["data"], max_frames=50)
    assert len(bank_frames) == len(bank) <= 50 and bank_frames.dtype == np.uint8
    steps = O.retrieval_steps(trace, 4)
    got = O.nearest_frames(trace.dream[steps], bank, bank_frames)
    want = [bank_frames[int(np.argmin([np.sum((z - b) ** 2) for b in bank]))] for z in trace.dream[steps]]
    np.testing.assert_array_equal(got, np.stack(want))
    assert (~trace.future_is_pad[steps]).all() and list(steps) == sorted(steps) and len(set(steps)) == 4
    assert np.diff(steps).min() >= 2 * n  # spread out: the most changing steps at least 2 N apart


# ----- HSA maps and logs ------------------------------------------------------------------------------------
def test_hsa_similarity_is_what_the_deployed_encoder_taps(env):
    trained = env["policies"]["hsa_only"]
    frames, instructions = O.held_out_frames(env["data"], n=6)
    assert len(frames) == len(instructions) == 6
    res = O.hsa_similarity(trained, frames, instructions)
    obs = [{"obs/tpv_rgb": frames.tpv[i], "obs/wrist_rgb": frames.wrist[i], "obs/tactile_rgb": frames.tactile[i],
            "obs/joint_pos": frames.joint_pos[i], "obs/gripper": frames.gripper[i], "instruction": instructions[i]}
           for i in range(len(frames))]
    trained.model.eval()
    with torch.no_grad():
        enc = trained.model.policy.encode(O.observation_batch(trained, obs), with_actions=False)
    tac = torch.nn.functional.normalize(enc.tap_tactile, dim=-1)
    want = torch.einsum("fsd,fgd->fsg", tac, torch.nn.functional.normalize(enc.tap_wrist, dim=-1))
    torch.testing.assert_close(res["sim_wrist"], want, rtol=1e-4, atol=1e-4)
    feat = hp.frozen_features(trained.model.policy, frames)
    assert res["hit_wrist"] == hp.hit_rate(res["sim_wrist"], feat.wrist_mask)
    init = initial_policy("hsa_only", SMOKE, env["root"] / "smoke" / "world_model_tactile")
    before = O.hsa_similarity(init, frames, instructions, normalizer=trained.normalizer)
    table = O.hsa_table({"init": before, "stage 1": res})
    assert list(table.columns) == ["model", "view", "hit_rate", "chance", "l_hsa"] and len(table) == 4


def test_loss_curves_read_every_log(env):
    runs = {**env["runs"], "hsa_only": env["root"] / "smoke" / "policies" / "hsa_only"}
    df = O.loss_curves(runs)
    for name, folder in runs.items():
        for log in sorted(Path(folder).glob("stage*/log.csv")):
            with open(log) as fh:
                rows = list(csv.DictReader(fh))
            sub = df[(df.run == name) & (df.stage == int(log.parent.name[-1]))]
            assert len(sub) == len(rows)
            np.testing.assert_allclose(sub["loss"].to_numpy(), [float(r["loss"]) for r in rows])
            assert list(sub.split) == [r["split"] for r in rows]
    assert df[df.run == "act"]["world"].isna().all() and df[df.run == "full"].stage.eq(2).all()
    assert set(O.loss_curves([runs["act"]]).run) == {"act"}


# ----- bad input --------------------------------------------------------------------------------------------
def test_bad_input_is_named(env, tmp_path):
    full, act = env["policies"]["full"], env["policies"]["act"]
    with pytest.raises(ValueError, match="stride must be an integer"):
        O.action_errors(full, env["data"], "smoke", stride=0)
    with pytest.raises(ValueError, match="batch_size must be an integer"):
        O.action_errors(full, env["data"], "smoke", batch_size=1.5)
    with pytest.raises(ValueError, match="files must be .* does not exist"):
        O.action_errors(full, tmp_path / "nothing.txt", "smoke")
    with pytest.raises(ValueError, match="preset 'cpu' is not the policy's"):
        O.action_errors(full, env["data"], "cpu")
    with pytest.raises(ValueError, match="files are not the episodes"):
        O.action_errors(full, env["files"][:4], "smoke")
    with pytest.raises(ValueError, match="policy must be a trained TDAPolicy"):
        O.action_errors(object(), env["data"], "smoke")
    with pytest.raises(ValueError, match="val_fraction must lie in"):
        O.mean_trajectory_errors(env["data"], "smoke", val_fraction=1.5)
    with pytest.raises(ValueError, match="policy must dream"):
        O.dream_errors(act, env["data"], "smoke")
    with pytest.raises(ValueError, match="policy must dream"):
        O.dream_trace(env["policies"]["hsa_only"], env["files"][0])
    with pytest.raises(ValueError, match="episode must be an episode .h5 file"):
        O.dream_trace(full, tmp_path / "x.h5")
    with pytest.raises(ValueError, match="latents and bank_latents must be"):
        O.nearest_frames(np.zeros((2, 3)), np.zeros((4, 5)), np.zeros((4, 1)))
    with pytest.raises(ValueError, match="bank_frames must hold one frame per bank latent"):
        O.nearest_frames(np.zeros((2, 3)), np.zeros((4, 3)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="run_folders must be a list"):
        O.loss_curves(str(tmp_path))
    with pytest.raises(ValueError, match="has no stage"):
        O.loss_curves([tmp_path])
    with pytest.raises(ValueError, match="variants must be drawn from"):
        ensure_policies(SMOKE, ["fulll"])
    with pytest.raises(ValueError, match="has no stage2/best or stage1/best"):
        O.final_checkpoint(tmp_path)
