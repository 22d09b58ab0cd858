"""Splitting a conversion into leaf-aligned boxes and stitching the parts back."""

from __future__ import annotations

import numpy as np
import pytest

from distmap.converters import _band
from distmap.converters.implicit import Box, Sphere, implicit_to_sdf
from distmap.converters.split import conversion_box, plan_boxes, stitch, stitch_sets
from distmap.errors import InvalidInputError, ResourceLimitError
from distmap.formats.grid import GridSet


def _convert_in_boxes(shape, h, boxes):
    return [implicit_to_sdf(shape, voxel_size=h, ijk_box=b) for b in boxes]


@pytest.mark.parametrize(("shape", "h", "levels"), [
    (Sphere(1.0), 1 / 240, {1, 2}),  # level-2 tiles inside, cut by the boxes
    (Sphere(0.7) - Box((0.6, 0.6, 2.0)), 1 / 60, {1}),
], ids=["sphere-240", "drilled-60"])
def test_parts_stitch_into_the_whole_bit_for_bit(shape, h, levels):
    whole = implicit_to_sdf(shape, voxel_size=h)
    assert set(np.unique(whole.tile_levels).tolist()) == levels
    lo, hi = conversion_box(*shape.bounds(), voxel_size=h, half_width=3.0)
    extent = hi - lo + 1
    boxes = plan_boxes(lo, hi, need=lambda a, b: float(np.prod(b - a + 1)), limit=float(np.prod(extent)) / 6)
    assert len(boxes) >= 6
    parts = _convert_in_boxes(shape, h, boxes)
    got = stitch(parts)
    assert got.equals(whole)  # same leaves, masks, tiles (folded back to level 2), values bit for bit
    assert got.leaf_values.view(np.uint32).tobytes() == whole.leaf_values.view(np.uint32).tobytes()


def test_plan_boxes_partition_the_box_on_leaf_boundaries():
    lo, hi = np.array([-40, 0, 16]), np.array([255, 63, 143])
    boxes = plan_boxes(lo, hi, need=lambda a, b: float(np.prod(b - a + 1)), limit=64.0**3)
    cover = np.zeros(tuple((hi - lo + 1) // 8), np.int32)
    for a, b in boxes:
        assert np.all(a % 8 == 0) and np.all((b + 1) % 8 == 0)
        assert np.prod(b - a + 1) <= 64**3
        sl = tuple(slice(int(x), int(y)) for x, y in zip((a - lo) // 8, (b + 1 - lo) // 8))
        cover[sl] += 1
    assert np.all(cover == 1)
    assert boxes == sorted(boxes, key=lambda x: tuple(x[0].tolist()))


@pytest.mark.parametrize(("kw", "error", "match"), [
    ({"limit": 10.0}, ResourceLimitError, "one 8\\^3-leaf box"),
    ({"limit": 600.0, "max_boxes": 10}, ResourceLimitError, "more than 10 boxes"),
], ids=["leaf-over-limit", "too-many"])
def test_plan_boxes_refuses(kw, error, match):
    with pytest.raises(error, match=match):
        plan_boxes([0, 0, 0], [63, 63, 63], need=lambda a, b: float(np.prod(b - a + 1)), **kw)


def test_plan_boxes_needs_a_leaf_aligned_box():
    with pytest.raises(InvalidInputError, match="not on 8\\^3 leaf boundaries"):
        plan_boxes([0, 0, 1], [63, 63, 63], need=lambda a, b: 0.0, limit=1.0)


@pytest.mark.parametrize(("box", "match"), [
    (((0, 0, 0), (7, 7, 8)), "multiple of 8"),
    (((0, 0, 4), (7, 7, 7)), "multiple of 8"),
    (((0, 0, 0.5), (7, 7, 7)), "whole voxel indices"),
    ("abc", "ijk_box must be"),
], ids=["end", "start", "fraction", "garbage"])
def test_ijk_box_is_checked(box, match):
    with pytest.raises(InvalidInputError, match=match):
        implicit_to_sdf(Sphere(0.5), voxel_size=0.1, ijk_box=box)


def test_a_box_far_from_the_shape_is_empty():
    g = implicit_to_sdf(Sphere(0.5), voxel_size=0.1, ijk_box=((800, 800, 800), (807, 807, 807)))
    assert g.leaf_count == 0 and g.tile_count == 0


def test_clip_tiles_keeps_the_part_inside():
    o, lv = _band.clip_tiles(np.array([[0, 0, 0]]), np.array([3], np.uint8), np.array([120, 0, 0]),
                             np.array([263, 127, 7]))
    # One level-2 tile (128..255 x 0..127 x 0..127 does not fit in z: 0..7 only), so level 1.
    assert set(lv.tolist()) == {1}
    assert len(o) == (264 - 120) // 8 * (128 // 8) * 1
    assert o[:, 0].min() == 120 and o[:, 0].max() == 256


def test_stitch_refuses_mismatched_or_overlapping_parts():
    a = implicit_to_sdf(Sphere(0.5), voxel_size=0.1)
    with pytest.raises(InvalidInputError, match="does not match part 0"):
        stitch([a, implicit_to_sdf(Sphere(0.5), voxel_size=0.2)])
    with pytest.raises(InvalidInputError, match="the parts overlap"):
        stitch([a, a])
    with pytest.raises(InvalidInputError, match="holds grids"):
        stitch_sets([GridSet([a]), GridSet([a.replace(name="other")])])
    with pytest.raises(InvalidInputError, match="at least one part"):
        stitch([])
