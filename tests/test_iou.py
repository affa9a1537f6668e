"""Tests of metrics.iou against the shapely twin, known answers and the op's edge-case rules."""

from __future__ import annotations

import math
import os
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fpeval.metrics import iou as iou_mod
from fpeval.metrics.iou import (
    iou_3d_aligned,
    iou_3d_matrix,
    iou_3d_sparse,
    iou_bev_aligned,
    iou_bev_matrix,
    iou_bev_sparse,
)
from tests.iou_reference import iou_reference, iou_reference_matrix, waymo_like_scene

PI = math.pi
TOL = 1e-9
HYPOTHESIS = settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


def box(x=0.0, y=0.0, z=0.0, length=2.0, width=1.0, height=1.5, yaw=0.0) -> np.ndarray:
    return np.array([[x, y, z, length, width, height, yaw]], dtype=np.float64)


def iou3(a: np.ndarray, b: np.ndarray) -> float:
    return float(iou_3d_aligned(a, b)[0])


def ioubev(a: np.ndarray, b: np.ndarray) -> float:
    return float(iou_bev_aligned(a, b)[0])


def raw_iou(a: np.ndarray, b: np.ndarray, is_3d: bool) -> np.ndarray:
    """The kernel's ratio before the final clamp."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    return iou_mod._aligned_kernel(a, b, is_3d, False)


def rigid_motion(boxes: np.ndarray, angle: float, shift: np.ndarray) -> np.ndarray:
    """Rotate about the origin by ``angle``, then translate by ``shift`` (3,)."""
    out = boxes.copy()
    c, s = math.cos(angle), math.sin(angle)
    out[:, 0] = c * boxes[:, 0] - s * boxes[:, 1]
    out[:, 1] = s * boxes[:, 0] + c * boxes[:, 1]
    out[:, :3] += shift
    out[:, 6] = boxes[:, 6] + angle
    return out


def random_near_pairs(
    rng: np.random.Generator, n: int, spread: float = 100.0
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs where b is placed near a, so most pairs overlap."""
    a = np.column_stack([
        rng.uniform(-spread, spread, (n, 3)),
        np.exp(rng.uniform(np.log(0.05), np.log(30.0), (n, 3))),
        rng.uniform(-2 * PI, 2 * PI, n),
    ])
    b = a.copy()
    b[:, 0:2] += rng.uniform(-0.7, 0.7, (n, 2)) * a[:, 3:4]
    b[:, 2] += rng.uniform(-0.7, 0.7, n) * a[:, 5]
    b[:, 3:6] *= np.exp(rng.uniform(-1.0, 1.0, (n, 3)))
    kind = rng.integers(0, 4, n)
    dyaw = np.select(
        [kind == 0, kind == 1, kind == 2],
        [0.0, rng.normal(0.0, 1e-6, n), rng.choice([PI / 2, PI, -PI / 2], n)],
        rng.uniform(-PI, PI, n),
    )
    b[:, 6] += dyaw
    return a, b


# --------------------------------------------------------------------------------------------
# hypothesis: agreement with shapely, symmetry, rigid motion
# --------------------------------------------------------------------------------------------

coord = st.floats(-200.0, 200.0)
dim = st.floats(0.02, 40.0)
angle = st.floats(-7.0, 7.0)
yaw_offset = st.one_of(
    st.just(0.0),
    st.floats(-1e-6, 1e-6),
    st.sampled_from([PI / 2, PI, -PI, 2 * PI, 1e-12]),
    st.floats(-PI, PI),
)


@st.composite
def near_pairs(draw) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = draw(coord), draw(coord), draw(st.floats(-5.0, 5.0))
    length, width, height = draw(dim), draw(dim), draw(dim)
    yaw = draw(angle)
    a = box(x, y, z, length, width, height, yaw)
    frac = st.floats(-1.2, 1.2)
    scale = st.floats(0.3, 3.0)
    b = box(
        x + draw(frac) * length,
        y + draw(frac) * width,
        z + draw(frac) * height,
        length * draw(scale),
        width * draw(scale),
        height * draw(scale),
        yaw + draw(yaw_offset),
    )
    return a, b


@HYPOTHESIS
@given(near_pairs())
def test_matches_shapely_twin(pair):
    a, b = pair
    assert abs(iou3(a, b) - iou_reference(a, b, True)[0]) <= TOL
    assert abs(ioubev(a, b) - iou_reference(a, b, False)[0]) <= TOL


@HYPOTHESIS
@given(near_pairs())
def test_symmetric_bit_for_bit(pair):
    a, b = pair
    assert iou3(a, b) == iou3(b, a)
    assert ioubev(a, b) == ioubev(b, a)


@HYPOTHESIS
@given(
    near_pairs(),
    st.floats(-PI, PI),
    st.sampled_from([0.0, 1.0, 1e3, 1e4, -1e4]),
    st.floats(-1.0, 1.0),
)
def test_rigid_motion_invariance(pair, rotation, distance, direction):
    a, b = pair
    shift = np.array([distance * math.cos(direction * PI), distance * math.sin(direction * PI),
                      direction * 10.0])
    a2, b2 = rigid_motion(a, rotation, shift), rigid_motion(b, rotation, shift)
    assert abs(iou3(a, b) - iou3(a2, b2)) <= TOL
    assert abs(ioubev(a, b) - ioubev(a2, b2)) <= TOL


def test_matches_shapely_twin_bulk():
    rng = np.random.default_rng(12345)
    a, b = random_near_pairs(rng, 20000)
    for is_3d, fn in ((True, iou_3d_aligned), (False, iou_bev_aligned)):
        ours = fn(a, b)
        ref = iou_reference(a, b, is_3d)
        assert np.max(np.abs(ours - ref)) <= TOL
        # The generator really produces overlapping pairs, mostly.
        assert np.mean(ours > 0) > 0.6


def test_city_scale_translation_bulk():
    rng = np.random.default_rng(7)
    a, b = random_near_pairs(rng, 5000, spread=20.0)
    base = iou_3d_aligned(a, b)
    for shift in ([1e4, -1e4, 0.0], [-3e4, 2e4, 5.0]):
        moved = iou_3d_aligned(a + np.r_[shift, 0, 0, 0, 0], b + np.r_[shift, 0, 0, 0, 0])
        assert np.max(np.abs(base - moved)) <= TOL


# --------------------------------------------------------------------------------------------
# identity, orientation equivalences
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, PI / 2, PI, -PI, 2 * PI, 0.3, -2.5, 100.0])
def test_identical_boxes_give_exactly_one(yaw):
    a = box(12.5, -7.25, 0.9, 4.6, 1.9, 1.7, yaw)
    assert iou3(a, a) == 1.0
    assert ioubev(a, a) == 1.0
    far = box(1e4 + 0.1, -1e4, 3.0, 0.5, 0.5, 1.8, yaw)
    assert iou3(far, far) == 1.0


@pytest.mark.parametrize("yaw", [0.0, PI / 2, PI, -PI, 2 * PI, 0.3, -2.5])
def test_heading_flip_and_lw_swap_give_one(yaw):
    a = box(3.0, 4.0, 1.0, 4.6, 1.9, 1.7, yaw)
    flipped = box(3.0, 4.0, 1.0, 4.6, 1.9, 1.7, yaw + PI)
    swapped = box(3.0, 4.0, 1.0, 1.9, 4.6, 1.7, yaw + PI / 2)
    swapped_other_way = box(3.0, 4.0, 1.0, 1.9, 4.6, 1.7, yaw - PI / 2)
    for other in (flipped, swapped, swapped_other_way):
        assert iou3(a, other) == pytest.approx(1.0, abs=1e-12)
        assert ioubev(a, other) == pytest.approx(1.0, abs=1e-12)


# --------------------------------------------------------------------------------------------
# known answers
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [0.0, 0.1, 0.25, 0.5, 0.9, 0.999])
def test_unit_cubes_shifted_along_x(d):
    a = box(0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0)
    b = box(d, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0)
    assert iou3(a, b) == pytest.approx((1 - d) / (1 + d), abs=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.4, PI / 2, 2.0, -PI, -1.1])
@pytest.mark.parametrize("d", [0.1, 1.0, 2.0, 3.5])
def test_box_shifted_along_its_heading(yaw, d):
    length = 4.0
    a = box(20.0, -30.0, 1.0, length, 1.8, 1.6, yaw)
    b = box(20.0 + d * math.cos(yaw), -30.0 + d * math.sin(yaw), 1.0, length, 1.8, 1.6, yaw)
    expected = (length - d) / (length + d)
    assert iou3(a, b) == pytest.approx(expected, abs=1e-12)
    assert ioubev(a, b) == pytest.approx(expected, abs=1e-12)


def test_z_shift_and_partial_height():
    a = box(0, 0, 0.0, 2, 2, 2, 0.3)
    b = box(0, 0, 1.0, 2, 2, 2, 0.3)  # half the height overlaps
    assert iou3(a, b) == pytest.approx(1 / 3, abs=1e-12)
    assert ioubev(a, b) == 1.0


def test_rotated_square_known_area():
    # Two unit squares, one rotated 45 degrees about the common centre: overlap is a regular
    # octagon of area 2 (sqrt 2 - 1) = 0.828...
    a = box(0, 0, 0, 1, 1, 1, 0.0)
    b = box(0, 0, 0, 1, 1, 1, PI / 4)
    inter = 2 * (math.sqrt(2) - 1)
    assert ioubev(a, b) == pytest.approx(inter / (2 - inter), abs=1e-12)


# --------------------------------------------------------------------------------------------
# adversarial geometry
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.3, PI / 2, 1.0, PI, -2.2])
def test_touching_edges_give_exactly_zero(yaw):
    a = box(5.0, 5.0, 0.0, 4.0, 2.0, 1.5, yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    end_to_end = box(5.0 + 4.0 * c, 5.0 + 4.0 * s, 0.0, 4.0, 2.0, 1.5, yaw)
    side_by_side = box(5.0 - 2.0 * s, 5.0 + 2.0 * c, 0.0, 4.0, 2.0, 1.5, yaw)
    corner_to_corner = box(5.0 + 4.0 * c - 2.0 * s, 5.0 + 4.0 * s + 2.0 * c, 0.0, 4.0, 2.0, 1.5,
                           yaw)
    for other in (end_to_end, side_by_side, corner_to_corner):
        assert iou3(a, other) == 0.0
        assert ioubev(a, other) == 0.0


@pytest.mark.parametrize("yaw", [0.0, 0.7, PI / 2, -PI])
def test_shared_edges_and_containment(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    big = box(1.0, 2.0, 0.0, 4.0, 2.0, 1.0, yaw)
    # Front half of the big box: shares three edges with it.
    half = box(1.0 + c, 2.0 + s, 0.0, 2.0, 2.0, 1.0, yaw)
    assert iou3(big, half) == pytest.approx(0.5, abs=1e-12)
    # A quarter in a corner: shares two edges.
    quarter = box(1.0 + c - 0.5 * s, 2.0 + s + 0.5 * c, 0.0, 2.0, 1.0, 1.0, yaw)
    assert iou3(big, quarter) == pytest.approx(0.25, abs=1e-12)
    # Strictly inside, rotated.
    inner = box(1.0, 2.0, 0.1, 1.0, 0.5, 0.5, yaw + 0.3)
    assert iou3(big, inner) == pytest.approx(0.25 / 8.0, abs=1e-12)
    # Same footprint, shorter and fully inside in z.
    assert iou3(big, box(1.0, 2.0, 0.0, 4.0, 2.0, 0.25, yaw)) == pytest.approx(0.25, abs=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.5, PI / 2, PI])
@pytest.mark.parametrize("delta", [1e-12, -1e-12, 1e-15, 1e-9])
def test_nearly_parallel_edges(yaw, delta):
    a = box(-4.0, 9.0, 0.0, 4.5, 1.9, 1.6, yaw)
    same = box(-4.0, 9.0, 0.0, 4.5, 1.9, 1.6, yaw + delta)
    assert iou3(a, same) == pytest.approx(1.0, abs=1e-8)
    c, s = math.cos(yaw), math.sin(yaw)
    shifted = box(-4.0 + 0.5 * c, 9.0 + 0.5 * s, 0.0, 4.5, 1.9, 1.6, yaw + delta)
    assert iou3(a, shifted) == pytest.approx(4.0 / 5.0, abs=1e-8)
    # Edges nearly collinear and just touching: almost-zero overlap.
    beside = box(-4.0 - 1.9 * s, 9.0 + 1.9 * c, 0.0, 4.5, 1.9, 1.6, yaw + delta)
    assert 0.0 <= iou3(a, beside) <= 1e-8
    for other in (same, shifted, beside):
        assert iou3(a, other) == pytest.approx(iou_reference(a, other)[0], abs=TOL)


def test_tiny_box_boundary():
    just_valid = 0.0100001
    a = box(0, 0, 0, just_valid, just_valid, just_valid, 0.2)
    assert iou3(a, a) == 1.0
    shifted = box(just_valid / 2, 0, 0, just_valid, just_valid, just_valid, 0.2 + PI)
    assert iou3(a, shifted) == pytest.approx(iou_reference(a, shifted)[0], abs=TOL)
    assert 0.0 < iou3(a, shifted) < 1.0
    big = box(0, 0, 0, 1.0, 1.0, 1.0, 0.0)
    assert iou3(a, big) == pytest.approx(just_valid**3, rel=1e-9)
    for column in (3, 4, 5):
        for bad in (0.01, float(np.float32(0.01)), 0.005, 0.0, -1.0):
            degenerate = a.copy()
            degenerate[0, column] = bad
            assert iou3(degenerate, degenerate) == 0.0
            assert iou3(big, degenerate) == 0.0
            assert iou3(degenerate, big) == 0.0
    assert float(np.float32(0.01)) <= 0.01  # why float32 1 cm counts as degenerate


def test_tiny_box_bev_ignores_height_like_the_op():
    a = box(0, 0, 0, 1.0, 1.0, 0.001, 0.0)
    assert iou3(a, a) == 0.0
    assert ioubev(a, a) == 1.0
    thin = box(0, 0, 0, 0.01, 1.0, 1.0, 0.0)
    assert ioubev(thin, thin) == 0.0


def test_huge_box_boundary():
    just_valid = 999_999.0
    a = box(0, 0, 0, just_valid, 2.0, 2.0, 0.1)
    assert iou3(a, a) == 1.0
    b = box(math.cos(0.1), math.sin(0.1), 0, just_valid, 2.0, 2.0, 0.1)  # 1 m along heading
    assert iou3(a, b) == pytest.approx((just_valid - 1) / (just_valid + 1), abs=1e-9)
    for column in (3, 4, 5):
        for bad in (1e6, 1e7, np.inf):
            huge = box(0, 0, 0, 5.0, 5.0, 5.0, 0.0)
            huge[0, column] = bad
            assert iou3(huge, huge) == 0.0
            assert ioubev(huge, huge) == 0.0  # ComputeIoU's gate includes the height for 2D


def test_z_disjoint_and_touching_give_zero():
    a = box(0, 0, 0.0, 2, 2, 1.0, 0)
    assert iou3(a, box(0, 0, 1.0, 2, 2, 1.0, 0)) == 0.0  # touching at z = 0.5
    assert iou3(a, box(0, 0, 3.0, 2, 2, 1.0, 0)) == 0.0
    assert iou3(a, box(0, 0, -1.0, 2, 2, 1.0, 0)) == 0.0
    assert ioubev(a, box(0, 0, 3.0, 2, 2, 1.0, 0)) == 1.0
    # Touching, with values whose sums round: same expressions as the op, so still 0.
    assert iou3(box(0, 0, 0.3, 2, 2, 0.2, 0), box(0, 0, 0.5, 2, 2, 0.2, 0)) == 0.0


def test_far_apart_give_zero():
    a = box(0, 0, 0, 4, 2, 1.5, 0.3)
    for x, y in ((10.0, 0.0), (1e5, 0.0), (0.0, -1e6), (1e300, 1e300), (-1e300, 1e300)):
        assert iou3(a, box(x, y, 0, 4, 2, 1.5, 0.3)) == 0.0
        assert ioubev(a, box(x, y, 0, 4, 2, 1.5, 0.3)) == 0.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_inputs_give_zero(bad):
    good = box(1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3)
    for column in range(7):
        broken = good.copy()
        broken[0, column] = bad
        pair_values = [iou3(good, broken), iou3(broken, good), iou3(broken, broken)]
        assert pair_values == [0.0, 0.0, 0.0]
        bev_values = [ioubev(good, broken), ioubev(broken, good), ioubev(broken, broken)]
        if column == 2 or (column == 5 and not bad > 0):
            # BEV ignores z, and the op's 2D path only gates the height with ">= 1e6", which
            # NaN and -inf pass.
            assert bev_values == [1.0, 1.0, 1.0]
        else:
            assert bev_values == [0.0, 0.0, 0.0]
        # The pruned matrix path drops the broken rows without disturbing the good ones.
        rows = np.vstack([good, broken])
        assert np.array_equal(iou_3d_matrix(rows, rows[::-1]), [[0.0, 1.0], [0.0, 0.0]])


def test_values_in_unit_interval_and_raw_ratio_needs_no_real_clamp():
    rng = np.random.default_rng(99)
    a, b = random_near_pairs(rng, 20000)
    # Add the adversarial families: identical, flipped, swapped, touching, huge and tiny.
    same = a.copy()
    flipped = a.copy()
    flipped[:, 6] += PI
    swapped = a[:, [0, 1, 2, 4, 3, 5, 6]].copy()
    swapped[:, 6] += PI / 2
    touching = a.copy()
    touching[:, 0] += a[:, 3] * np.cos(a[:, 6])
    touching[:, 1] += a[:, 3] * np.sin(a[:, 6])
    scaled_huge = a * np.r_[1, 1, 1, 3e4, 3e4, 3e4, 1]
    scaled_tiny = a * np.r_[1, 1, 1, 1e-3, 1e-3, 1e-3, 1]
    left = np.vstack([a, a, a, a, a, scaled_huge, scaled_tiny])
    right = np.vstack([b, same, flipped, swapped, touching, scaled_huge, scaled_tiny])
    for is_3d in (True, False):
        raw = raw_iou(left, right, is_3d)
        assert not np.isnan(raw).any()
        assert raw.min() >= -1e-12 and raw.max() <= 1.0 + 1e-12
        clamped = iou_3d_aligned(left, right) if is_3d else iou_bev_aligned(left, right)
        assert clamped.min() >= 0.0 and clamped.max() <= 1.0
        assert np.max(np.abs(clamped - raw)) <= 1e-12


# --------------------------------------------------------------------------------------------
# matrix / sparse forms
# --------------------------------------------------------------------------------------------


def all_pairs_aligned(a: np.ndarray, b: np.ndarray, is_3d: bool) -> np.ndarray:
    m, n = a.shape[0], b.shape[0]
    fn = iou_3d_aligned if is_3d else iou_bev_aligned
    return fn(np.repeat(a, n, axis=0), np.tile(b, (m, 1))).reshape(m, n)


@pytest.mark.parametrize("is_3d", [True, False])
def test_matrix_and_sparse_equal_aligned_on_a_scene(is_3d):
    rng = np.random.default_rng(2024)
    gt, pred = waymo_like_scene(rng, 300, 300)
    # Exact duplicates, a heading flip, and invalid rows must go through the matrix path too.
    pred[:5] = gt[:5]
    pred[5, :6], pred[5, 6] = gt[6, :6], gt[6, 6] + PI
    pred[6, 3] = 0.0
    pred[7, 0] = np.nan
    dense = all_pairs_aligned(pred, gt, is_3d)
    matrix = (iou_3d_matrix if is_3d else iou_bev_matrix)(pred, gt)
    assert matrix.shape == (300, 300) and matrix.dtype == np.float64
    assert np.array_equal(matrix, dense)
    rows, cols, values = (iou_3d_sparse if is_3d else iou_bev_sparse)(pred, gt)
    assert rows.dtype == np.int64 and cols.dtype == np.int64 and values.dtype == np.float64
    nz_rows, nz_cols = np.nonzero(dense)
    assert np.array_equal(rows, nz_rows) and np.array_equal(cols, nz_cols)
    assert np.array_equal(values, dense[nz_rows, nz_cols])
    assert (values > 0).all()
    # A realistic scene has many overlapping pairs and is far from dense.
    assert 300 <= values.size < 0.05 * dense.size
    # And the scene agrees with shapely where the boxes are near each other.
    near = np.abs(pred[:, None, 0] - gt[None, :, 0]) < 12
    near &= np.abs(pred[:, None, 1] - gt[None, :, 1]) < 12
    i, j = np.nonzero(near)
    ref = iou_reference(pred[i], gt[j], is_3d)
    assert np.max(np.abs(ref - dense[i, j])) <= TOL


def test_matrix_small_cases_and_shapes():
    rng = np.random.default_rng(5)
    a, b = random_near_pairs(rng, 40, spread=3.0)
    assert np.array_equal(iou_3d_matrix(a, b), all_pairs_aligned(a, b, True))
    assert np.max(np.abs(iou_3d_matrix(a, b) - iou_reference_matrix(a, b))) <= TOL
    assert np.array_equal(iou_bev_matrix(a[:7], b), all_pairs_aligned(a[:7], b, False))
    empty = np.zeros((0, 7))
    assert iou_3d_matrix(empty, b).shape == (0, 40)
    assert iou_3d_matrix(a, empty).shape == (40, 0)
    assert iou_3d_aligned(empty, empty).shape == (0,)
    rows, cols, values = iou_3d_sparse(empty, b)
    assert rows.shape == cols.shape == values.shape == (0,)
    # float32 input is widened exactly, as the op does with its float32 tensors.
    a32 = a.astype(np.float32)
    assert np.array_equal(iou_3d_matrix(a32, b), iou_3d_matrix(a32.astype(np.float64), b))
    with pytest.raises(ValueError):
        iou_3d_matrix(np.zeros((3, 6)), b)
    with pytest.raises(ValueError):
        iou_3d_aligned(a[:3], b[:4])


def test_matrix_with_one_large_box_still_exact():
    # A very large box widens every x-window; the result must not change.
    rng = np.random.default_rng(11)
    gt, pred = waymo_like_scene(rng, 120, 150)
    pred[0] = [0.0, 0.0, 1.0, 5e5, 3.0, 2.0, 0.2]
    assert np.array_equal(iou_3d_matrix(pred, gt), all_pairs_aligned(pred, gt, True))


# --------------------------------------------------------------------------------------------
# the official op as oracle (own venv, skipped when absent)
# --------------------------------------------------------------------------------------------

_ORACLE_PYTHON = (
    Path(os.environ.get("FPEVAL_ORACLE_HOME", Path.home() / ".cache" / "fpeval-oracles"))
    / "waymo" / "bin" / "python"
)

_ORACLE_SCRIPT = textwrap.dedent(
    """
    import os, sys
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    import numpy as np
    from waymo_open_dataset import label_pb2
    from waymo_open_dataset.metrics.python import matcher
    data = np.load(sys.argv[1])
    out = {}
    for name, box_type in (("iou3d", label_pb2.Label.Box.TYPE_3D),
                           ("ioubev", label_pb2.Label.Box.TYPE_2D)):
        a = data["a"].reshape(-1, 1, 7)
        b = data["b"].reshape(-1, 1, 7)
        # One prediction and one GT per batch element: the matched IoU is the pair's IoU;
        # with a threshold of 1e-30 only zero IoUs go unmatched.
        res = matcher.match(a, b, iou=1e-30, box_type=box_type)
        values = np.zeros(a.shape[0])
        values[res.prediction_ids.numpy()] = res.ious.numpy()
        out[name] = values
    np.savez(sys.argv[2], **out)
    """
)


@pytest.mark.oracle
@pytest.mark.skipif(not _ORACLE_PYTHON.exists(), reason="waymo oracle venv not built")
def test_against_official_op(tmp_path):
    rng = np.random.default_rng(31)
    a, b = random_near_pairs(rng, 3000, spread=60.0)
    a[:, 3:6] = np.clip(a[:, 3:6], 0.05, 20.0)
    b[:, 3:6] = np.clip(b[:, 3:6], 0.05, 20.0)
    gt, pred = waymo_like_scene(rng, 60, 80)
    rows, cols, _ = iou_3d_sparse(pred, gt)
    base = box(5.0, -3.0, 1.0, 4.0, 2.0, 1.5, 0.4)
    c, s = math.cos(0.4), math.sin(0.4)
    special = np.vstack([
        base,  # identical
        box(5.0, -3.0, 1.0, 4.0, 2.0, 1.5, 0.4 + PI),  # flipped
        box(5.0, -3.0, 1.0, 2.0, 4.0, 1.5, 0.4 + PI / 2),  # l/w swapped
        box(5.0 + 4 * c, -3.0 + 4 * s, 1.0, 4.0, 2.0, 1.5, 0.4),  # touching end to end
        box(5.0 + c, -3.0 + s, 1.0, 2.0, 2.0, 1.5, 0.4),  # shared edges
        box(5.0, -3.0, 2.5, 4.0, 2.0, 1.5, 0.4),  # touching in z
        box(5.0, -3.0, 1.0, 0.01, 2.0, 1.5, 0.4),  # 1 cm: degenerate
        box(5.0, -3.0, 1.0, 0.0100001, 2.0, 1.5, 0.4),  # just valid
        box(5.0, -3.0, 1.0, 4.0, 2.0, 1e6, 0.4),  # huge height
        box(5.0, -3.0, 1.0, 4.0, 2.0, 1.5, 0.4 + 1e-6),  # nearly parallel
    ])
    a = np.vstack([a, pred[rows], np.repeat(base, len(special), axis=0)]).astype(np.float32)
    b = np.vstack([b, gt[cols], special]).astype(np.float32)
    # The Match op takes the *bottom* z and adds h / 2.0 in double (matcher_ops.cc :
    # ParseBoxTensor); give it bottoms and compare on the centres it rebuilds.
    for boxes in (a, b):
        boxes[:, 2] = (boxes[:, 2].astype(np.float64) - 0.5 * boxes[:, 5]).astype(np.float32)
    np.savez(tmp_path / "pairs.npz", a=a, b=b)
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    a64[:, 2] += a64[:, 5] / 2.0
    b64[:, 2] += b64[:, 5] / 2.0
    proc = subprocess.run(
        [str(_ORACLE_PYTHON), "-c", _ORACLE_SCRIPT, str(tmp_path / "pairs.npz"),
         str(tmp_path / "out.npz")],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    official = np.load(tmp_path / "out.npz")
    for name, ours in (("iou3d", iou_3d_aligned(a64, b64)), ("ioubev", iou_bev_aligned(a64, b64))):
        theirs = official[name].astype(np.float32)
        # The op returns float32; ours rounded to float32 lies within one float32 ulp of it.
        gap = np.abs(ours.astype(np.float32) - theirs)
        assert (gap <= np.spacing(np.maximum(theirs, np.float32(1e-30)))).all(), name
        assert np.max(np.abs(ours - theirs)) <= 6e-8, name
        # Exactly the same pairs are zero (touching, degenerate, disjoint in z).
        assert np.array_equal(ours == 0.0, theirs == 0.0), name


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_indexed_iou_equals_aligned_iou_of_the_gathered_rows(monkeypatch, workers):
    from fpeval.metrics.iou import iou_3d_indexed

    monkeypatch.setattr(iou_mod, "INDEXED_PAIRS_PER_THREAD", 100)  # threads even on a small input
    rng = np.random.default_rng(7)
    a, b = random_near_pairs(rng, 3000)
    a[::97, 3] = np.nan  # invalid rows give 0, as in the aligned kernel
    rows_a = rng.integers(0, len(a), 5000)
    rows_b = np.where(rng.random(5000) < 0.5, rows_a, rng.integers(0, len(b), 5000))
    want = iou_3d_aligned(a[rows_a], b[rows_b])
    got = iou_3d_indexed(a.astype(np.float32) if workers == 3 else a, b, rows_a, rows_b, workers)
    if workers == 3:  # float32 boxes are widened exactly, as everywhere
        want = iou_3d_aligned(a.astype(np.float32)[rows_a], b[rows_b])
    np.testing.assert_array_equal(got, want)
    assert (got > 0).mean() > 0.3
    assert iou_3d_indexed(a, b, rows_a[:0], rows_b[:0]).shape == (0,)
    with pytest.raises(ValueError, match="rows_b holds an index outside"):
        iou_3d_indexed(a, b, rows_a[:2], np.array([0, len(b)]))
    with pytest.raises(ValueError, match="one length"):
        iou_3d_indexed(a, b, rows_a[:2], rows_b[:3])
