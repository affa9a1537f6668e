from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from fpeval import dataset
from fpeval.dataset import TABLE_COLUMNS, Meta, make_dataset
from fpeval.errors import FormatError
from fpeval.synthetic import SceneSpec, synthetic_ground_truth, synthetic_predictions

ROOT = Path(__file__).resolve().parents[1]


def small_gt() -> dataset.Dataset:
    return synthetic_ground_truth(SceneSpec(frames=5, gt_per_frame=8, seed=3))


def test_round_trip_is_exact(tmp_path):
    gt = small_gt()
    pred = synthetic_predictions(gt, SceneSpec(frames=5, gt_per_frame=8, pred_per_frame=20, seed=3))
    for ds, name in ((gt, "gt.npz"), (pred, "pred.npz")):
        dataset.save(ds, tmp_path / name)
        back = dataset.load(tmp_path / name)
        assert back.meta == ds.meta
        for table in ("frames", "boxes", "sweeps", "racks"):
            a, b = getattr(ds, table), getattr(back, table)
            assert a.keys() == b.keys()
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
                assert a[k].dtype == b[k].dtype
        np.testing.assert_array_equal(back.frame_offsets, ds.frame_offsets)


def test_file_holds_no_pickles(tmp_path):
    dataset.save(small_gt(), tmp_path / "gt.npz")
    with np.load(tmp_path / "gt.npz", allow_pickle=False) as npz:
        for name in npz.files:
            assert npz[name].dtype != object


def test_make_dataset_sorts_by_frame_stably():
    meta = Meta(kind="gt", dataset="custom", box_frame="ego", class_names=("a", "b"))
    ds = make_dataset(
        meta, frames={"frame_id": ["f0", "f1", "f2"]},
        boxes={"center": np.arange(12.0).reshape(4, 3), "size": np.ones((4, 3)), "yaw": np.zeros(4), "label": [0, 1, 1, 0]},
        box_frame=np.array([2, 0, 2, 0]),
    )
    np.testing.assert_array_equal(ds.frame_offsets, [0, 2, 2, 4])
    np.testing.assert_array_equal(ds.center[:, 0], [3, 9, 0, 6])
    kept = ds.select_boxes(np.array([False, True, True, True]))
    np.testing.assert_array_equal(kept.frame_offsets, [0, 1, 1, 3])
    np.testing.assert_array_equal(kept.box_frame_index(), [0, 2, 2])


def _corrupt(tmp_path: Path, **changes) -> Path:
    """Save a valid file, then rewrite some arrays directly (bypassing validation)."""
    path = tmp_path / "x.npz"
    dataset.save(small_gt(), path)
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v(arrays[k]) if callable(v) else v
    np.savez(path, **arrays)
    return path


def _set(row: int, value, col: int | None = None):
    def change(a):
        a = a.copy()
        if col is None:
            a[row] = value
        else:
            a[row, col] = value
        return a
    return change


@pytest.mark.parametrize(
    "changes, field, row",
    [
        ({"center": _set(4, np.nan, 1)}, "center", 4),
        ({"size": _set(7, -1.0, 2)}, "size", 7),
        ({"size": _set(2, 0.0, 0)}, "size", 2),
        ({"yaw": _set(3, np.inf)}, "yaw", 3),
        ({"velocity": _set(5, np.inf, 0)}, "velocity", 5),
        ({"label": _set(6, 9)}, "label", 6),
        ({"label": _set(1, -1)}, "label", 1),
        ({"attribute": _set(2, 4)}, "attribute", 2),
        ({"num_points": _set(8, -5)}, "num_points", 8),
        ({"frame_id": _set(3, "synthetic-0003-0000_1500000000000000")}, "frame_id", 3),
        ({"frame_offsets": _set(2, 1000)}, "frame_offsets", 3),
        ({"label": lambda a: a.astype(np.int64)}, "label", None),
        ({"center": lambda a: a[:, :2].copy()}, "center", None),
        ({"ego_pose": None}, "ego_pose", None),
        ({"bogus": np.zeros(3)}, "bogus", None),
    ],
)
def test_validation_names_file_field_and_row(tmp_path, changes, field, row):
    path = _corrupt(tmp_path, **changes)
    with pytest.raises(FormatError) as info:
        dataset.load(path)
    err = info.value
    assert err.path == str(path)
    assert err.field == field
    if row is not None:
        assert err.row == row
    assert str(err).startswith(f"{path}: {field}")


def _pose_with(rot: np.ndarray, row: int):
    def change(poses):
        poses = poses.copy()
        poses[row, :3, :3] = rot
        return poses
    return change


@pytest.mark.parametrize("rot, words", [
    (np.diag([1.0, 1.0, -1.0]), "det = -1;"),  # orthonormal but a reflection
    (np.diag([1.0, 1.02, 1.0]), "max |R^T R - I| = 0.0404, det = 1.02;"),
])
def test_poses_must_be_rotations(tmp_path, rot, words):
    path = _corrupt(tmp_path, ego_pose=_pose_with(rot, 3))
    with pytest.raises(FormatError) as info:
        dataset.load(path)
    assert info.value.field == "ego_pose" and info.value.row == 3
    assert words in str(info.value)


def test_pose_determinants_equal_lapack():
    rng = np.random.default_rng(3)
    m = rng.normal(size=(500, 3, 3))
    np.testing.assert_allclose(dataset._det3(m), np.linalg.det(m), rtol=1e-12, atol=1e-12)


def test_prediction_scores_must_be_finite(tmp_path):
    gt = small_gt()
    pred = synthetic_predictions(gt, SceneSpec(frames=5, seed=3))
    pred.boxes["score"][11] = np.nan
    with pytest.raises(FormatError, match="score row 11"):
        dataset.save(pred, tmp_path / "p.npz")
    assert not (tmp_path / "p.npz").exists()


def _strings_with(values: dict[int, str], width: int = 12):
    """A change for _corrupt: the unicode column widened to ``width``, ``values`` put at their rows."""
    def change(a):
        a = a.astype(f"<U{width}")
        for row, value in values.items():
            a[row] = value
        return a
    return change


def _code_point_at(row: int, col: int, value: int):
    """A change for _corrupt: one raw UTF-32 code unit written into a unicode column (any value)."""
    def change(a):
        a = a.copy()
        a.view(np.uint32).reshape(len(a), -1)[row, col] = value
        return a
    return change


CONTROL = "control character in <the value>"
BEYOND = "string with code points beyond U+10FFFF (not Unicode)"


@pytest.mark.parametrize("block", [None, 4])  # the scan's default block, and a block of one row
@pytest.mark.parametrize(
    "column, change, row, problem",
    [
        ("track_id", _strings_with({5: "ob\x07j", 7: "x\x01"}), 5, CONTROL),
        ("track_id", _strings_with({6: "\x1fobj"}), 6, CONTROL),
        ("track_id", _strings_with({9: "obj\x01"}), 9, CONTROL),
        ("track_id", _strings_with({4: "ob\x7fj"}), 4, CONTROL),
        ("track_id", _strings_with({3: "ob\x85j", 8: "ob\x9fj"}), 3, CONTROL),
        ("track_id", _strings_with({8: "ob\x9fj"}), 8, CONTROL),
        ("track_id", _strings_with({11: "a\x00b"}), 11, CONTROL),
        ("track_id", _strings_with({34: "\x00b"}), 34, CONTROL),  # the last row
        ("frame_id", _strings_with({2: "seq\x1b[0m"}, width=40), 2, CONTROL),
        ("track_id", _code_point_at(6, 1, 0x110000), 6, BEYOND),
        ("track_id", _code_point_at(2, 0, 0xFFFFFFFF), 2, BEYOND),
        ("lidar_path", _code_point_at(3, 0, 0x7FFFFFFF), 3, BEYOND),
    ],
)
def test_bad_strings_are_reported_at_their_first_row(tmp_path, monkeypatch, block, column, change, row, problem):
    if block is not None:
        monkeypatch.setattr(dataset, "_SCAN_BLOCK", block)
    path = _corrupt(tmp_path, **{column: change})
    with pytest.raises(FormatError) as info:
        dataset.load(path)
    if problem is CONTROL:  # the value as repr shows it (NumPy 2: np.str_('...'))
        with np.load(path) as npz:
            problem = f"control character in {npz[column][row]!r}"
    assert str(info.value) == f"{path}: {column} row {row}: {problem}"


def test_clean_strings_pass_with_nul_padding_and_non_ascii(tmp_path, monkeypatch):
    monkeypatch.setattr(dataset, "_SCAN_BLOCK", 16)
    path = _corrupt(tmp_path, track_id=_strings_with({0: "", 1: "é\xa0 ~", 2: "\U0010ffff", 3: "a" * 12, 4: "\u2028"}))
    assert dataset.load(path).boxes["track_id"][1] == "é\xa0 ~"


def test_code_points_beyond_unicode_are_found_in_big_endian_columns(tmp_path):
    def big_endian(a):
        b = a.astype(">U8")
        b.view(">u4").reshape(len(b), -1)[3, 1] = 0x110000
        return b
    path = _corrupt(tmp_path, track_id=big_endian)
    with pytest.raises(FormatError, match="track_id row 3: string with code points beyond U"):
        dataset.load(path)


def test_control_characters_are_found_in_big_endian_columns(tmp_path):
    def big_endian(a):
        b = a.astype(">U8")
        b.view(">u4").reshape(len(b), -1)[5, 1] = 0x07  # BEL
        return b
    path = _corrupt(tmp_path, track_id=big_endian)
    with pytest.raises(FormatError, match="track_id row 5: control character"):
        dataset.load(path)
    clean = _corrupt(tmp_path, track_id=lambda a: a.astype(">U8"))
    assert dataset.load(clean).num_boxes > 5  # a clean big-endian column loads


def _control_rows_twin(cp: np.ndarray) -> np.ndarray:
    """(N, W) uint32 -> (N,) bool: the per-row mask of dataset._check_no_control's slow path."""
    ctrl = ((cp >= 1) & (cp < 0x20)) | ((cp >= 0x7F) & (cp < 0xA0))
    ctrl[:, :-1] |= (cp[:, :-1] == 0) & (cp[:, 1:] != 0)
    return ctrl.any(axis=1)


@pytest.mark.parametrize("block", [1, 7, 64, 1 << 18])
def test_control_scan_equals_the_per_row_mask(monkeypatch, block):
    monkeypatch.setattr(dataset, "_SCAN_BLOCK", block)
    rng = np.random.default_rng(block)
    edges = np.array([0, 1, 0x1F, 0x20, 0x41, 0x7E, 0x7F, 0x80, 0x9F, 0xA0, 0xFF, 0x17F, 0x10FFFF], dtype=np.uint32)
    verdicts = set()
    for trial in range(300):
        n, w = int(rng.integers(1, 9)), int(rng.integers(1, 6))
        cp = rng.choice(edges[3:], size=(n, w)).astype(np.uint32) if trial % 3 else rng.choice(edges, size=(n, w)).astype(np.uint32)
        for i in range(n):  # NUL padding of random length (whole rows empty too)
            cp[i, w - int(rng.integers(0, w + 1)):] = 0
        if trial % 5 == 0:  # one odd code point somewhere
            cp[rng.integers(n), rng.integers(w)] = rng.choice(edges)
        arr = cp.view(f"<U{w}").reshape(n)
        want = not _control_rows_twin(cp).any()
        assert dataset._no_control_characters(arr, cp) == want, cp.tolist()
        verdicts.add(want)
    assert verdicts == {True, False}


def test_bad_meta_and_non_npz(tmp_path):
    path = _corrupt(tmp_path, meta=np.array('{"kind": "gt"}'))
    with pytest.raises(FormatError, match="meta: missing key 'dataset'"):
        dataset.load(path)
    path = _corrupt(tmp_path, meta=np.array('{"kind": "truth", "dataset": "waymo", "box_frame": "ego", "class_names": ["a"]}'))
    with pytest.raises(FormatError, match="kind 'truth'"):
        dataset.load(path)
    (tmp_path / "t.npz").write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="not an npz archive"):
        dataset.load(tmp_path / "t.npz")
    with pytest.raises(FormatError, match="no such file"):
        dataset.load(tmp_path / "missing.npz")


def test_truncated_file_is_rejected(tmp_path):
    dataset.save(small_gt(), tmp_path / "gt.npz")
    data = (tmp_path / "gt.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError):
        dataset.load(tmp_path / "cut.npz")


def test_failed_save_leaves_no_file(tmp_path):
    ds = small_gt()
    dataset.save(ds, tmp_path / "gt.npz")
    before = (tmp_path / "gt.npz").read_bytes()
    ds.boxes["center"][0, 0] = np.nan
    with pytest.raises(FormatError):
        dataset.save(ds, tmp_path / "gt.npz")
    assert (tmp_path / "gt.npz").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.npz"]


def test_concatenate_shards(tmp_path):
    gt = small_gt()
    a = gt.select_boxes(np.ones(gt.num_boxes, bool))
    first = dataset.Dataset(**{**a.__dict__, "frames": {k: v[:2] for k, v in a.frames.items()},
                               "boxes": {k: v[: a.frame_offsets[2]] for k, v in a.boxes.items()},
                               "frame_offsets": a.frame_offsets[:3],
                               "sweep_offsets": a.sweep_offsets[:3], "rack_offsets": a.rack_offsets[:3]})
    rest = dataset.Dataset(**{**a.__dict__, "frames": {k: v[2:] for k, v in a.frames.items()},
                              "boxes": {k: v[a.frame_offsets[2]:] for k, v in a.boxes.items()},
                              "frame_offsets": a.frame_offsets[2:] - a.frame_offsets[2],
                              "sweep_offsets": a.sweep_offsets[2:], "rack_offsets": a.rack_offsets[2:]})
    merged = dataset.concatenate([first, rest])
    np.testing.assert_array_equal(merged.frame_offsets, gt.frame_offsets)
    np.testing.assert_array_equal(merged.center, gt.center)
    with pytest.raises(FormatError, match="duplicate frame id"):
        dataset.concatenate([first, first])


def test_docs_list_every_column():
    doc = (ROOT / "docs" / "format.md").read_text()
    for cols in TABLE_COLUMNS.values():
        for name in cols:
            assert f"`{name}`" in doc, name


def test_is_fpeval_file(tmp_path):
    dataset.save(small_gt(), tmp_path / "gt.npz")
    assert dataset.is_fpeval_file(tmp_path / "gt.npz")
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as zf:
        zf.writestr("x.npy", b"")
    assert not dataset.is_fpeval_file(tmp_path / "other.zip")


def test_outputs_get_ordinary_permissions(tmp_path):
    import os
    dataset.save(small_gt(), tmp_path / "gt.npz")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "gt.npz").stat().st_mode & 0o777 == 0o666 & ~umask


@pytest.mark.parametrize("member", [0, 5])
def test_ctrl_c_inside_a_member_open_is_the_interrupt_and_leaves_no_file(tmp_path, monkeypatch, member):
    # zipfile marks a member as open before building its compressor: an interrupt there used to
    # surface as "ValueError: Can't close the ZIP file while there is an open writing handle"
    import gc
    import sys

    calls = []
    real = zipfile._get_compressor

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == member + 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(zipfile, "_get_compressor", interrupted)
    out = tmp_path / "gt.npz"
    with pytest.raises(KeyboardInterrupt):
        dataset.save(small_gt(), out)
    gc.collect()
    assert len(calls) == member + 1
    assert list(tmp_path.iterdir()) == [] and unraisable == []
    monkeypatch.setattr(zipfile, "_get_compressor", real)
    dataset.save(small_gt(), out)
    np.testing.assert_array_equal(dataset.load(out).boxes["center"], small_gt().boxes["center"])


def _npz_with(tmp_path: Path, arrays: dict[str, np.ndarray]) -> Path:
    path = tmp_path / "arrays.npz"
    np.savez(path, **arrays)
    return path


def test_member_reader_equals_np_load_for_every_kind_of_array(tmp_path):
    arrays = {
        "f8": np.arange(12.0).reshape(3, 4), "f4": np.linspace(0, 1, 7, dtype=np.float32),
        "i8": np.arange(-5, 5), "b": np.array([True, False, True]), "u": np.array(["a", "", "segment-1"]),
        "zero_d": np.array('{"kind": "gt"}'), "empty": np.zeros((0, 7)), "empty_u": np.zeros(0, dtype="<U1"),
        "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)), "u0": np.zeros(3, dtype="<U0"),
    }
    path = _npz_with(tmp_path, arrays)
    with zipfile.ZipFile(path) as zf, np.load(path) as ref:
        for name, want in arrays.items():
            got = dataset._read_npy(zf, name)
            assert got.dtype == ref[name].dtype and got.shape == ref[name].shape, name
            np.testing.assert_array_equal(got, ref[name])
            np.testing.assert_array_equal(got, want)
            assert got.flags.writeable
    # version 2.0 headers (numpy writes them for very long headers)
    with zipfile.ZipFile(tmp_path / "v2.npz", "w") as zf:
        with zf.open("x.npy", "w") as fh:
            np.lib.format.write_array(fh, np.arange(4.0), version=(2, 0))
    with zipfile.ZipFile(tmp_path / "v2.npz") as zf:
        np.testing.assert_array_equal(dataset._read_npy(zf, "x"), np.arange(4.0))


def test_member_reader_refuses_truncated_data_and_a_header_that_promises_too_much(tmp_path):
    with zipfile.ZipFile(tmp_path / "bad.npz", "w") as zf:
        with zf.open("short.npy", "w") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
            fh.write(b"\0" * 64)
        with zf.open("cut.npy", "w") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (10,)})
            fh.write(b"\0" * 72)  # 8 bytes short
    with zipfile.ZipFile(tmp_path / "bad.npz") as zf:
        for name in ("short", "cut"):  # the first refused before allocating 8 TB
            with pytest.raises(ValueError, match="promises more data"):
                dataset._read_npy(zf, name)
    with zipfile.ZipFile(tmp_path / "worse.npz", "w") as zf:
        for name, header in (("dtype", "{'descr': '<z9', 'fortran_order': False, 'shape': (3,), }"), ("text", "{garbage")):
            text = header.ljust(117) + "\n"
            with zf.open(f"{name}.npy", "w") as fh:
                fh.write(b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode() + bytes(24))
    with zipfile.ZipFile(tmp_path / "worse.npz") as zf:
        with pytest.raises(ValueError, match="bad .npy dtype '<z9'"):
            dataset._read_npy(zf, "dtype")
        with pytest.raises(ValueError, match="not a .npy header"):
            dataset._read_npy(zf, "text")


def test_npy_headers_build_no_ast_and_other_headers_parse_under_the_lock(tmp_path, monkeypatch):
    # CPython 3.11 raises SystemError when two threads build ASTs at once (numpy parses headers
    # with ast.literal_eval; numba's compiler uses ast.parse too)
    import ast
    from concurrent.futures import ThreadPoolExecutor

    real = ast.literal_eval
    calls = []

    def recorded(text):
        calls.append(dataset._HEADER_LOCK.locked())
        return real(text)

    monkeypatch.setattr(ast, "literal_eval", recorded)
    path = tmp_path / "gt.npz"
    dataset.save(small_gt(), path)
    monkeypatch.setattr(dataset, "_PARALLEL_READ_BYTES", 0)  # the two-thread member reader too
    with ThreadPoolExecutor(4) as pool:
        loaded = list(pool.map(lambda _: dataset.load(path), range(8)))
    assert calls == []  # every header of an fpeval file is a plain one
    for ds in loaded:
        np.testing.assert_array_equal(ds.boxes["center"], small_gt().boxes["center"])
    # a header numpy writes for another kind of array goes to literal_eval, under the lock
    stamps = np.array(["2026-12-24"], dtype="datetime64[D]")
    other = _npz_with(tmp_path, {"stamps": stamps})
    with zipfile.ZipFile(other) as zf:
        np.testing.assert_array_equal(dataset._read_npy(zf, "stamps"), stamps)
    assert calls == [True]
