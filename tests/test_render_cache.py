"""The render cache's file handling: round trip, coarser strides, unreadable entries, pruning old fields."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from ipens_plugin.surface.render_cache import FrameRender, RenderCache, frame_key


def _render(height: int = 6, width: int = 8, seed: int = 0) -> FrameRender:
    rng = np.random.default_rng(seed)
    return FrameRender(
        rgb=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
        depth=rng.random((height, width), dtype=np.float32),
        accumulation=rng.random((height, width), dtype=np.float32),
        box_depth=rng.random((height, width), dtype=np.float32),
        box_accumulation=rng.random((height, width), dtype=np.float32),
        box=np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]),
        stride=1,
    )


def test_round_trip_and_keys(tmp_path):
    cache, render = RenderCache(tmp_path), _render()
    camera = np.arange(18, dtype=np.float64)
    key = frame_key(camera, 1, render.box)
    assert cache.load("field-a", key) is None
    cache.save("field-a", key, render)
    back = cache.load("field-a", key)
    for name in ("rgb", "depth", "accumulation", "box_depth", "box_accumulation", "box"):
        assert np.array_equal(getattr(back, name), getattr(render, name))
    assert (cache.hits, cache.misses) == (1, 1)
    assert frame_key(camera, 2, render.box) != key
    assert frame_key(camera + 1e-3, 1, render.box) != key
    assert frame_key(camera, 1, render.box * 1.01) != key
    assert not list(tmp_path.rglob("*.tmp"))


def test_every_keeps_every_stride_th_ray():
    render = _render()
    half = render.every(2)
    assert half.rgb.shape == (3, 4, 3) and (half.stride, half.step) == (1, 2)
    assert np.array_equal(half.depth, render.depth[::2, ::2])
    with pytest.raises(ValueError):
        half_rendered = FrameRender(**{**render.__dict__, "stride": 2})
        half_rendered.every(3)


def test_unreadable_entry_is_a_miss(tmp_path):
    cache = RenderCache(tmp_path)
    (tmp_path / "field").mkdir()
    (tmp_path / "field" / "broken.npz").write_bytes(b"not a numpy file")
    assert cache.load("field", "broken") is None


def test_only_the_most_recent_fields_are_kept(tmp_path):
    cache = RenderCache(tmp_path, keep_fields=2)
    for index, field in enumerate(("old", "middle", "new")):
        cache.save(field, "frame", _render())
        stamp = time.time() - 100 + index
        os.utime(tmp_path / field, (stamp, stamp))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["middle", "new"]


def test_no_root_caches_nothing(tmp_path):
    cache = RenderCache(None)
    cache.save("field", "frame", _render())
    assert cache.load("field", "frame") is None
