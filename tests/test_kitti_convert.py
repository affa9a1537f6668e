"""KITTI converters and the protocol's inputs: label folders, result folders, pickles, LiDAR boxes, export."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

import fpeval
from fpeval import dataset
from fpeval.converters.kitti_calib import (
    Calib,
    camera_to_lidar,
    image_boxes,
    lidar_to_camera,
    parse_calib,
)
from fpeval.converters.kitti_labels import read_kitti
from fpeval.converters.kitti_results import read_results, write_results
from fpeval.errors import InputError
from fpeval.metrics.kitti import evaluate_boxes, load_config
from tests.fuzz_inputs import run
from tests.kitti_cases import make_case
from tests.kitti_files import (
    P2,
    R0,
    TR,
    calib_text,
    png_header,
    rounded,
    write_results_folder,
    write_root,
)

CFG = load_config()


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kitti")
    gt, dt = make_case(21, frames=6, gt_per_frame=8, fp_per_frame=4)
    gt, dt = rounded(gt), rounded(dt)
    ids = write_root(tmp, gt)
    write_results_folder(tmp / "results", dt)
    g = read_kitti(tmp / "training", "val")
    dataset.save(g, tmp / "gt.npz")
    return {"tmp": tmp, "gt": gt, "dt": dt, "ids": ids, "gt_ds": g}


def _ap(result):
    return result.metrics["AP_R40"]["standard"]


def test_labels_are_kept_verbatim(kitti):
    g, gt = kitti["gt_ds"], kitti["gt"]
    assert g.meta.dataset == "kitti" and g.meta.kind == "gt"
    assert g.frame_id.tolist() == kitti["ids"]
    names = np.asarray(g.meta.class_names)[g.label]
    assert names.tolist() == gt.names.tolist()
    np.testing.assert_array_equal(g.boxes["kitti_bbox"], gt.bbox)
    np.testing.assert_array_equal(g.boxes["kitti_alpha"], gt.alpha)
    np.testing.assert_array_equal(g.boxes["kitti_truncated"], gt.truncated)
    np.testing.assert_array_equal(g.boxes["kitti_occluded"], gt.occluded)
    np.testing.assert_array_equal(g.boxes["kitti_location"], gt.cam[:, :3])
    np.testing.assert_array_equal(g.boxes["kitti_dimensions"], gt.cam[:, [4, 5, 3]])  # h, w, l
    np.testing.assert_array_equal(g.boxes["kitti_rotation_y"], gt.cam[:, 6])
    assert g.frames["image_shape"].tolist() == [[375, 1242]] * g.num_frames
    np.testing.assert_array_equal(g.frames["kitti_P2"][0], P2)
    # DontCare rows: no 3D box
    dc = names == "DontCare"
    assert dc.any() and (g.size[dc] == 0).all() and g.meta.allow_zero_size


def test_lidar_boxes_as_openpcdet(kitti):
    g = kitti["gt_ds"]
    calib = Calib(P2, R0, TR)
    real = np.asarray(g.meta.class_names)[g.label] != "DontCare"
    # OpenPCDet's rect_to_lidar: inv((R0_ext @ V2C_ext).T) on row vectors, + h / 2 in z
    r0 = np.eye(4)
    r0[:3, :3] = R0
    v2c = np.eye(4)
    v2c[:3] = TR
    loc = g.boxes["kitti_location"][real]
    hom = np.concatenate([loc, np.ones((len(loc), 1))], axis=1)
    expect = (hom @ np.linalg.inv((r0 @ v2c).T))[:, :3]
    expect[:, 2] += g.boxes["kitti_dimensions"][real, 0] / 2
    np.testing.assert_allclose(g.center[real], expect, atol=1e-9)
    np.testing.assert_allclose(g.yaw[real], -(g.boxes["kitti_rotation_y"][real] + np.pi / 2))
    dims = g.boxes["kitti_dimensions"][real]
    np.testing.assert_array_equal(g.size[real], dims[:, [2, 1, 0]])  # l, w, h
    # and back
    loc2, dims2, ry2 = lidar_to_camera(g.center[real], g.size[real], g.yaw[real], calib)
    np.testing.assert_allclose(loc2, loc, atol=1e-9)
    np.testing.assert_allclose(dims2, dims)
    np.testing.assert_allclose(ry2, g.boxes["kitti_rotation_y"][real])
    c, s, y = camera_to_lidar(loc, dims, g.boxes["kitti_rotation_y"][real], calib)
    np.testing.assert_allclose(c, g.center[real])


def test_image_box_of_a_box_straight_ahead():
    calib = Calib(P2, R0, TR)
    # a 4 m car 20 m ahead, facing along x: its 2D box is centred near the principal point
    box = image_boxes(np.array([[0.0, 1.6, 20.0]]), np.array([[1.5, 1.6, 4.0]]), np.array([0.0]), calib, (375, 1242))[0]
    cx = (box[0] + box[2]) / 2
    assert abs(cx - (609.5593 + 44.85728 / 20)) < 2
    assert box[3] > box[1] and 0 <= box[0] < box[2] <= 1241


def test_score_files_equal_the_metric(kitti):
    tmp = kitti["tmp"]
    ref = evaluate_boxes(kitti["gt"], kitti["dt"], CFG, "exact")
    for preds in (tmp / "results",):
        res = fpeval.score(str(preds), str(tmp / "gt.npz"))
        for cls in CFG.classes:
            for d in CFG.difficulties:
                assert _ap(res)[cls]["3d"][d] == ref.ap[("3d", cls, "standard", d)]["AP_R40"]
                assert _ap(res)[cls]["bbox"][d] == ref.ap[("bbox", cls, "standard", d)]["AP_R40"]
    # the GT folder itself is read too
    res2 = fpeval.score(str(tmp / "results"), str(tmp / "training"))
    assert res2.metrics["AP_R40"] == res.metrics["AP_R40"]


def test_cli_convert_export_round_trip(kitti, capsys, tmp_path):
    tmp = kitti["tmp"]
    code, out, err = run(capsys, "convert", "kitti", tmp / "training", "--split", "val", "-o", tmp_path / "gt.npz", "--json")
    assert code == 0, err
    assert json.loads(out)["frames"] == 6
    code, out, err = run(capsys, "convert", "kitti-results", tmp / "results", "--gt", tmp_path / "gt.npz",
                         "-o", tmp_path / "pred.npz", "--json")
    assert code == 0, err
    code, out, err = run(capsys, "export", "kitti", tmp_path / "pred.npz", "-o", tmp_path / "sub", "--json")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == [f"{i}.txt" for i in kitti["ids"]]
    for fid in kitti["ids"]:
        assert (tmp_path / "sub" / f"{fid}.txt").read_text().splitlines() == [
            " ".join([line.split()[0], "-1", "-1", *[f"{float(v):.4f}" for v in line.split()[3:]]])
            for line in (tmp / "results" / f"{fid}.txt").read_text().splitlines()]
    code, out, err = run(capsys, "score", tmp_path / "sub", tmp_path / "gt.npz", "--json")
    assert code == 0, err
    code2, out2, _ = run(capsys, "score", tmp_path / "pred.npz", tmp_path / "gt.npz", "--json", "--kitti-iou", "legacy")
    assert code2 == 0
    ours, legacy = json.loads(out), json.loads(out2)
    assert ours["iou_mode"] == "exact" and legacy["iou_mode"] == "legacy"
    assert ours["AP_R40"]["standard"]["Car"]["bbox"] == legacy["AP_R40"]["standard"]["Car"]["bbox"]
    # an existing non-empty folder is refused, nothing written
    code, out, err = run(capsys, "export", "kitti", tmp_path / "pred.npz", "-o", tmp_path / "sub")
    assert code == 1 and "not an empty folder" in err


def test_annos_pickle_and_lidar_arrays(kitti, tmp_path):
    tmp, dt = kitti["tmp"], kitti["dt"]
    annos = []
    for f, fid in enumerate(kitti["ids"]):
        s, e = dt.offsets[f], dt.offsets[f + 1]
        annos.append({"name": dt.names[s:e], "truncated": np.full(e - s, -1.0), "occluded": np.full(e - s, -1),
                      "alpha": dt.alpha[s:e], "bbox": dt.bbox[s:e], "dimensions": dt.cam[s:e, 3:6],  # l, h, w
                      "location": dt.cam[s:e, :3], "rotation_y": dt.cam[s:e, 6], "score": dt.score[s:e],
                      "frame_id": fid})
    with open(tmp_path / "result.pkl", "wb") as f:
        pickle.dump(annos, f)
    a = fpeval.score(str(tmp_path / "result.pkl"), str(tmp / "gt.npz"))
    b = fpeval.score(str(tmp / "results"), str(tmp / "gt.npz"))
    assert a.metrics["AP_R40"] == b.metrics["AP_R40"] and a.metrics["AP_R11"] == b.metrics["AP_R11"]
    # LiDAR boxes as plain arrays: camera boxes come back through the calibration
    preds = read_results(tmp / "results", kitti["gt_ds"])
    arrays = {"frame_id": np.repeat(preds.frame_id, np.diff(preds.frame_offsets)), "boxes": preds.boxes7(),
              "score": preds.score, "label": preds.label}
    c = fpeval.score(arrays, str(tmp / "gt.npz"))
    assert any("derived through" in n for n in c.notes)
    # 3D / BEV use only the 3D boxes: equal to the file's up to the 2-decimal rounding of the file
    for cls in CFG.classes:
        for d in CFG.difficulties:
            assert abs(c.metrics["AP_R40"]["standard"][cls]["bev"][d] - b.metrics["AP_R40"]["standard"][cls]["bev"][d]) < 30


def test_bad_label_line_names_file_and_row(kitti, tmp_path, capsys):
    root = tmp_path / "training"
    (root / "label_2").mkdir(parents=True)
    (root / "calib").mkdir()
    (root / "label_2" / "000000.txt").write_text("Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 1.6 10 0\nCar 0 0 0 1 2 3\n")
    (root / "calib" / "000000.txt").write_text(calib_text())
    code, out, err = run(capsys, "convert", "kitti", root, "-o", tmp_path / "gt.npz")
    assert code == 1 and "000000.txt" in err and "row 1" in err and "Traceback" not in err
    assert not (tmp_path / "gt.npz").exists()
    (root / "calib" / "000000.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(InputError, match="P2"):
        parse_calib(root / "calib" / "000000.txt")


def test_png_header_size():
    from fpeval.converters.kitti_labels import png_shape

    p = __import__("pathlib").Path(__import__("tempfile").mkdtemp()) / "a.png"
    p.write_bytes(png_header(1224, 370))
    assert png_shape(p) == (370, 1224)


def test_export_needs_calibration_for_lidar_only(kitti, tmp_path):
    preds = read_results(kitti["tmp"] / "results", kitti["gt_ds"])
    lidar_only = preds.select_boxes(np.ones(preds.num_boxes, dtype=bool))
    lidar_only = type(preds)(**{**lidar_only.__dict__, "boxes": {k: v for k, v in lidar_only.boxes.items()
                                                                  if not k.startswith("kitti_")},
                                "frames": {k: v for k, v in lidar_only.frames.items() if not k.startswith("kitti_")}})
    with pytest.raises(InputError, match="--gt"):
        write_results(lidar_only, tmp_path / "out")
    files = write_results(lidar_only, tmp_path / "out", kitti["gt_ds"])
    assert len(files) == preds.num_frames


def test_det3d_dict_pickle(kitti, tmp_path):
    from fpeval.det3d_boxes import fpeval_to_det3d

    preds = read_results(kitti["tmp"] / "results", kitti["gt_ds"])
    names = np.asarray(preds.meta.class_names)[preds.label]
    order = ("Car", "Pedestrian", "Cyclist")
    keep = np.isin(names, order)
    sel = preds.select_boxes(keep)
    doc = {}
    for f, fid in enumerate(sel.frame_id.tolist()):
        s = sel.frame_boxes(f)
        doc[fid] = {"box3d_lidar": fpeval_to_det3d(sel.center[s], sel.size[s], sel.yaw[s]).astype(np.float32),
                    "scores": sel.score[s].astype(np.float32),
                    "label_preds": np.array([order.index(n) for n in np.asarray(sel.meta.class_names)[sel.label[s]]])}
    with open(tmp_path / "prediction.pkl", "wb") as fh:
        pickle.dump(doc, fh)
    res = fpeval.score(str(tmp_path / "prediction.pkl"), str(kitti["tmp"] / "gt.npz"))
    assert any("derived through" in n for n in res.notes)
    # the same float32 boxes given as plain LiDAR arrays: the same numbers exactly
    from fpeval.det3d_boxes import det3d_to_fpeval

    rows = [det3d_to_fpeval(doc[fid]["box3d_lidar"]) for fid in sel.frame_id.tolist() if len(doc[fid]["scores"])]
    boxes = np.concatenate([np.concatenate([c, sz, y[:, None]], axis=1) for c, sz, y, _ in rows])
    arrays = {"frame_id": np.repeat(sel.frame_id, np.diff(sel.frame_offsets)), "boxes": boxes,
              "score": np.concatenate([doc[f]["scores"] for f in sel.frame_id.tolist()]).astype(np.float64),
              "name": np.asarray(sel.meta.class_names)[sel.label]}
    ref = fpeval.score(arrays, str(kitti["tmp"] / "gt.npz"))
    assert res.metrics["AP_R40"] == ref.metrics["AP_R40"] and res.metrics["AP_R11"] == ref.metrics["AP_R11"]
    assert res.metrics["counts"]["pred"] == int(keep.sum())


def test_inspect_result_folder_without_gt(kitti, capsys):
    code, out, err = run(capsys, "inspect", kitti["tmp"] / "results", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["type"] == "kitti_results" and doc["files"] == 6
    assert doc["detections"] == len(kitti["dt"].names)
    code, out, err = run(capsys, "inspect", kitti["tmp"] / "training", "--json")
    assert code == 0, err
    assert json.loads(out)["boxes"] == len(kitti["gt"].names)
