"""The perception probe: can the cameras localise the fit at approach?"""

import numpy as np
import pytest
from conftest import fake_episode

from dtlib.data.episode import write_episode
from dtlib.eval.perception_probe import ApproachFrames, ProbeConfig, approach_frames, episode_split, fit_probe


def _blob_frames(n_eps: int = 16, per_ep: int = 12, seed: int = 0) -> ApproachFrames:
    """Frames whose bright square sits where the target says: a probe with sight must find it."""
    rng = np.random.default_rng(seed)
    n = n_eps * per_ep
    target = rng.uniform(-4, 4, (n, 2)).astype(np.float32)
    images = np.zeros((n, 36, 64, 3), np.uint8)
    for i, (x, y) in enumerate(target):
        r, c = int(18 + 3 * y), int(32 + 5 * x)
        images[i, r - 2:r + 3, c - 2:c + 3] = 255
    return ApproachFrames(images, target, np.full(n, 30.0, np.float32), np.repeat(np.arange(n_eps), per_ep))


def test_a_visible_target_is_localised_far_better_than_the_mean():
    res = fit_probe(_blob_frames(), ProbeConfig(epochs=60, seed=0))
    assert res["baseline_rms_mm"] > 3.0
    assert res["rms_mm"] < 0.35 * res["baseline_rms_mm"]
    assert res["episodes_train"] + res["episodes_test"] == 16


def test_an_invisible_target_is_not():
    frames = _blob_frames()
    frames.images[:] = 0  # nothing to see: the probe can do no better than the mean
    res = fit_probe(frames, ProbeConfig(epochs=10, seed=0))
    assert res["rms_mm"] > 0.8 * res["baseline_rms_mm"]


def test_split_holds_out_whole_episodes():
    episode = np.repeat(np.arange(10), 5)
    train, test = episode_split(episode, 0.3, seed=1)
    assert not set(episode[train]) & set(episode[test]) and len(set(episode[test])) == 3
    with pytest.raises(ValueError, match="at least two episodes"):
        episode_split(np.zeros(4, int), 0.3, 0)


def test_approach_frames_pick_the_heights_and_the_relative_position(tmp_path):
    arrays, attrs = fake_episode(T=20)
    z = np.linspace(0.08, 0.0, 20)  # the tip descends from 80 mm above the fixture to its top
    arrays["privileged/object_pose"][:, 0, :3] = np.c_[np.full(20, 0.501), np.full(20, -0.002), 0.1 + z]
    arrays["privileged/object_pose"][:, 1, :3] = [0.5, 0.0, 0.1]
    write_episode(tmp_path / "e.h5", arrays, attrs)
    frames = approach_frames([tmp_path / "e.h5"], "wrist")
    height = z * 1000
    keep = (height >= 15) & (height <= 50)
    assert np.allclose(frames.height_mm, height[keep], atol=1e-3)
    assert np.allclose(frames.target_mm, [[-1.0, 2.0]] * keep.sum(), atol=1e-3)
    assert np.array_equal(frames.images, arrays["obs/wrist_rgb"][keep])
    with pytest.raises(ValueError, match="camera must be one of"):
        approach_frames([tmp_path / "e.h5"], "top")
    with pytest.raises(ValueError, match="no frame of 1 episodes"):
        approach_frames([tmp_path / "e.h5"], "tpv", height_mm=(200.0, 300.0))


class _Centroid:
    """A stand-in trunk whose one 'token' is the bright blob's centroid: features that locate the fit linearly."""

    def features(self, images):
        import torch

        x = np.asarray(images, np.float64).mean(-1)
        rows, cols = np.indices(x.shape[1:])
        w = x.reshape(len(x), -1) + 1e-9
        f = np.stack([(w * rows.ravel()).sum(1) / w.sum(1), (w * cols.ravel()).sum(1) / w.sum(1)], 1)
        return torch.from_numpy(f[:, None, :].astype(np.float32))


class _Blind:
    def features(self, images):
        import torch

        return torch.zeros(len(images), 1, 2)


def test_feature_probe_reads_what_the_features_locate(tmp_path):
    from dtlib.eval.perception_probe import feature_probe

    rng = np.random.default_rng(0)
    files = []
    (tmp_path / "peg_in_hole").mkdir()
    for e in range(12):
        arrays, attrs = fake_episode(T=20, seed=e)
        off = rng.uniform(-0.004, 0.004, 2)
        z = np.linspace(0.08, 0.0, 20)
        arrays["privileged/object_pose"][:, 0, :3] = np.c_[np.full(20, 0.5 - off[0]), np.full(20, -off[1]), 0.1 + z]
        arrays["privileged/object_pose"][:, 1, :3] = [0.5, 0.0, 0.1]
        for cam in ("wrist", "tpv"):
            img = np.zeros_like(arrays[f"obs/{cam}_rgb"])
            H, W = img.shape[1:3]
            r, c = int(H / 2 + off[1] * 500), int(W / 2 + off[0] * 800)
            img[:, r - 1:r + 2, c - 1:c + 2] = 255
            arrays[f"obs/{cam}_rgb"] = img
        files.append(tmp_path / "peg_in_hole" / f"e{e}.h5")
        write_episode(files[-1], arrays, attrs)
    table = feature_probe(files[:9], files[9:], {"sees": {"wrist": _Centroid(), "tpv": _Centroid()},
                                                  "blind": {"wrist": _Blind(), "tpv": _Blind()},
                                                  "wrist_only": {"wrist": _Centroid()}},
                          tasks=["peg_in_hole"], stride=1)
    assert set(table[table.encoder == "wrist_only"].camera) == {"wrist"}  # a camera it lacks is skipped
    rms = table.set_index(["encoder", "camera"])["rms_mm"]
    base = float(table["baseline_rms_mm"].iloc[0])
    assert base > 1.0
    assert rms["sees"].max() < 0.5 * base  # pixel rounding of the blob limits it, not the probe
    assert rms["blind"].min() > 0.8 * base
    with pytest.raises(ValueError, match="training and held-out episodes of 'usb_insert'"):
        feature_probe(files[:9], files[9:], {"b": {"wrist": _Blind(), "tpv": _Blind()}}, tasks=["usb_insert"])


@pytest.mark.parametrize("text, parsed", [("72x128/2", ((72, 128), 2)), ("36x64/4", ((36, 64), 4))])
def test_a_trunk_spec_parses_to_its_size_and_depth(text, parsed):
    from dtlib.eval.perception_probe import parse_trunk

    assert parse_trunk(text) == parsed


@pytest.mark.parametrize("bad", ["72x128", "72-128/2", "72x128/5", "4x4/2", "axb/1"])
def test_a_malformed_trunk_spec_is_refused_with_the_expected_form(bad):
    from dtlib.eval.perception_probe import parse_trunk

    with pytest.raises(ValueError, match="HxW/L|L one of"):
        parse_trunk(bad)
