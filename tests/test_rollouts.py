"""dtlib.figures.rollouts: composed frames against hand-built tiles, videos read back with imageio, bad input."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from dtlib.figures import rollouts as R


def recorded(T=5, H=8, W=12, h=4, w=6, seed=0):
    rng = np.random.default_rng(seed)
    return {"obs/tpv_rgb": rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
            "obs/wrist_rgb": rng.integers(0, 256, (T, H // 2, W // 2, 3), dtype=np.uint8),
            "obs/tactile_rgb": rng.integers(0, 256, (T, 2, h, w, 3), dtype=np.uint8)}


def test_compose_is_the_four_streams_side_by_side_at_the_tpv_height():
    f = recorded()
    img = R.compose(f, 3, gap=2)
    tpv = f["obs/tpv_rgb"][3]
    wrist = f["obs/wrist_rgb"][3].repeat(2, 0).repeat(2, 1)  # 4×6 → 8×12: nearest neighbour is a repeat
    left, right = (f["obs/tactile_rgb"][3][s].repeat(2, 0).repeat(2, 1) for s in range(2))
    gap = np.full((8, 2, 3), 255, np.uint8)
    np.testing.assert_array_equal(img, np.concatenate([tpv, gap, wrist, gap, left, gap, right], 1))


def test_videos_round_trip_frame_count_and_size(tmp_path):
    f = recorded(T=6, H=16, W=24, h=8, w=12)
    gif = R.write_video(tmp_path / "t.gif", f, fps=10)
    frames = iio.imread(gif, index=None)
    assert frames.shape[0] == 6 and frames.shape[1:3] == R.video_frames(f).shape[1:3]
    flat = {k: np.where(v > 127, 255, 0).astype(np.uint8) for k, v in f.items()}  # 8 colours: GIF keeps them
    exact = iio.imread(R.write_video(tmp_path / "flat.gif", flat), index=None)
    np.testing.assert_array_equal(exact[4][..., :3], R.video_frames(flat)[4])
    mp4 = R.write_video(tmp_path / "t.mp4", f, fps=10, every=2)
    assert mp4.stat().st_size > 0 and not list(tmp_path.glob(".*tmp*"))
    assert iio.imread(mp4, index=None).shape[0] == 3  # steps 0, 2, 4


def test_bad_input_is_named(tmp_path):
    f = recorded()
    with pytest.raises(ValueError, match="missing"):
        R.compose({"obs/tpv_rgb": f["obs/tpv_rgb"]}, 0)
    with pytest.raises(ValueError, match="t must index"):
        R.compose(f, 5)
    with pytest.raises(ValueError, match="path must end"):
        R.write_video(tmp_path / "x.avi", f)
    with pytest.raises(ValueError, match="same number"):
        R.compose({**f, "obs/wrist_rgb": f["obs/wrist_rgb"][:2]}, 0)
    with pytest.raises(ValueError, match="k must be"):
        R.keyframe_strip(f, 0)
