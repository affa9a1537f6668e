"""nuScenes conversion: tables -> GT npz (against the devkit), results JSON <-> predictions npz."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fpeval import dataset
from fpeval.converters import nuscenes_results, nuscenes_tables
from fpeval.converters.nuscenes_tables import convert_tables, iter_record_blocks, quaternion_yaw
from fpeval.errors import InputError
from fpeval.synthetic_nuscenes import (
    NuScenesSpec,
    ResultsSpec,
    synthetic_results,
    write_dataroot,
    write_results,
)
from tests.cli import CliResult, invoke
from tests.oracles import run_oracle


def run_cli(*args: object) -> CliResult:
    return invoke(*args)


def assert_one_line_error(proc: CliResult, *fragments: str) -> None:
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fpeval: error: "), proc.stderr
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])


# ---- dataroots shared by the tests ---------------------------------------------------------
CASES = {
    "trainval-val": (NuScenesSpec(version="v1.0-trainval", scenes={"val": 3, "train": 1}, samples_per_scene=12, seed=0), "val"),
    "trainval-train-shuffled": (NuScenesSpec(version="v1.0-trainval", scenes={"train": 3, "val": 1}, samples_per_scene=10,
                                             seed=1, grouped_annotations=False, other_sensors=True), "train"),
    "mini-val": (NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 2, "mini_train": 1}, samples_per_scene=15,
                              annotations_per_sample=45, seed=2, sweeps=9), "mini_val"),
    "mini-train-shuffled": (NuScenesSpec(version="v1.0-mini", scenes={"mini_train": 3, "mini_val": 1}, samples_per_scene=8,
                                         seed=3, grouped_annotations=False, tilted_rotations=0.3), "mini_train"),
    "trainval-custom-split": (NuScenesSpec(version="v1.0-trainval", scenes={"val": 2, "train": 2}, samples_per_scene=9,
                                           seed=4), "my_split"),
}


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, Path]:
    out = {}
    for name, (spec, split) in CASES.items():
        root = tmp_path_factory.mktemp(name)
        write_dataroot(root, spec)
        if split == "my_split":
            scenes = json.loads((root / spec.version / "scene.json").read_text())
            names = [s["name"] for s in scenes]
            (root / spec.version / "splits.json").write_text(json.dumps({"my_split": [names[3], names[0]], "other": names[1:2]}))
        out[name] = root
    return out


@pytest.fixture(scope="module")
def val_gt(roots) -> dataset.Dataset:
    spec, split = CASES["trainval-val"]
    return convert_tables(roots["trainval-val"], spec.version, split)


# ---- GT against the devkit -----------------------------------------------------------------
@pytest.mark.oracle
@pytest.mark.parametrize("case", [c if c == "trainval-val" else pytest.param(c, marks=pytest.mark.slow) for c in CASES])
def test_gt_equals_devkit_load_gt(case, roots, tmp_path):  # one devkit start per case: one in the default tier
    spec, split = CASES[case]
    root = roots[case]
    ref_path = tmp_path / "devkit.npz"
    run_oracle("nuscenes", "nuscenes_gt_runner.py", root, spec.version, split, ref_path)
    ref = np.load(ref_path)
    gt = convert_tables(root, spec.version, split)
    dataset.save(gt, tmp_path / "gt.npz")
    gt = dataset.load(tmp_path / "gt.npz")
    names = np.array(gt.meta.class_names)
    attrs = np.array([*gt.meta.attribute_names, ""])

    # frames: the split's samples in sample-table order
    np.testing.assert_array_equal(gt.frame_id, ref["frame_sample"])
    np.testing.assert_array_equal(gt.frames["timestamp_us"], ref["frame_timestamp"])
    np.testing.assert_array_equal(gt.frames["scene_name"], ref["frame_scene"])
    np.testing.assert_array_equal(gt.frames["lidar_path"], ref["frame_lidar_path"])
    np.testing.assert_array_equal(gt.frames["ego_pose"], ref["frame_ego_pose"])  # bit-exact
    np.testing.assert_array_equal(gt.frames["lidar_to_ego"], ref["frame_lidar_to_ego"])

    # boxes, box by box, in the devkit's order
    assert gt.num_boxes == len(ref["box_sample"]) > 100
    np.testing.assert_array_equal(gt.frame_id[gt.box_frame_index()], ref["box_sample"])
    np.testing.assert_array_equal(gt.center, ref["translation"])
    np.testing.assert_array_equal(gt.size[:, [1, 0, 2]], ref["size"])
    np.testing.assert_array_equal(gt.boxes["rotation"], ref["rotation"])
    np.testing.assert_array_equal(gt.boxes["velocity"], ref["velocity"])  # NaN positions equal too
    np.testing.assert_array_equal(gt.boxes["num_points"] + gt.boxes["num_radar_points"], ref["num_pts"])
    np.testing.assert_array_equal(names[gt.label], ref["detection_name"])
    np.testing.assert_array_equal(attrs[gt.boxes["attribute"]], ref["attribute_name"])
    # yaw: the devkit's np.arctan2 is numpy 1.26's, which on an AVX-512 CPU is SVML's (up to
    # 2 ulp from libm's atan2, measured); fpeval's numpy 2 is libm's there. Same bits elsewhere.
    np.testing.assert_array_max_ulp(gt.yaw, ref["yaw"], maxulp=2)
    ego_t = gt.frames["ego_pose"][gt.box_frame_index(), :3, 3]
    np.testing.assert_array_equal(gt.center - ego_t, ref["ego_translation"])
    np.testing.assert_array_equal(gt.boxes["in_bike_rack"], ref["in_rack"])

    # the data really exercises the rules
    vel_nan = np.isnan(gt.boxes["velocity"][:, 0])
    assert 0 < vel_nan.sum() < gt.num_boxes
    assert ((gt.boxes["num_points"] == 0) & (gt.boxes["num_radar_points"] == 0)).any()
    assert ((gt.boxes["num_points"] == 0) & (gt.boxes["num_radar_points"] > 0)).any()
    assert (gt.boxes["attribute"] == -1).any() and (gt.boxes["attribute"] >= 0).any()

    # sweeps: det3d's chain and transform computed with the devkit's tables
    sweep_frame = np.repeat(np.arange(gt.num_frames), np.diff(gt.sweep_offsets))
    np.testing.assert_array_equal(sweep_frame, ref["sweep_frame"])
    np.testing.assert_array_equal(gt.sweeps["sweep_path"], ref["sweep_path"])
    np.testing.assert_array_equal(gt.sweeps["sweep_time_lag"], ref["sweep_time_lag"])
    np.testing.assert_allclose(gt.sweeps["sweep_to_lidar"], ref["sweep_transform"], rtol=0, atol=1e-9)
    assert len(sweep_frame) > 5 * gt.num_frames


@pytest.mark.oracle
def test_racks_and_in_rack_flags_are_exercised(roots):
    spec, split = CASES["mini-val"]
    gt = convert_tables(roots["mini-val"], spec.version, split)
    assert gt.rack_offsets[-1] > 0
    assert gt.boxes["in_bike_rack"].any() and not gt.boxes["in_bike_rack"].all()
    # racks are (l, w, h) like boxes: the generator's racks are 8 m long, 2.5 m wide
    np.testing.assert_allclose(gt.racks["rack_size"][0], [8.0, 2.5, 1.3])


@pytest.mark.oracle
@pytest.mark.parametrize("problem", ["two_attributes", "version"])
def test_devkit_and_converter_refuse_the_same_inputs(problem, tmp_path):
    spec = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 1}, samples_per_scene=4, seed=5,
                        two_attributes=problem == "two_attributes")
    write_dataroot(tmp_path / "root", spec)
    split = "mini_val" if problem == "two_attributes" else "val"
    run_oracle("nuscenes", "nuscenes_gt_runner.py", tmp_path / "root", spec.version, split, tmp_path / "ref.npz")
    devkit_error = json.loads((tmp_path / "ref.npz.json").read_text())["error"]
    assert ("more than one attribute" in devkit_error) if problem == "two_attributes" else ("not compatible" in devkit_error)
    proc = run_cli("convert", "nuscenes", tmp_path / "root", "--version", spec.version, "--split", split, "-o", tmp_path / "gt.npz")
    assert_one_line_error(proc, *(("attributes", "annotation") if problem == "two_attributes" else ("--split", "mini")))
    assert not (tmp_path / "gt.npz").exists()


# ---- GT without the devkit -----------------------------------------------------------------
def test_cli_convert_writes_a_valid_file(roots, tmp_path):
    spec, split = CASES["trainval-val"]
    proc = run_cli("convert", "nuscenes", roots["trainval-val"], "--version", spec.version, "--split", split,
                   "-o", tmp_path / "gt.npz", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    gt = dataset.load(tmp_path / "gt.npz")
    assert summary["samples"] == gt.num_frames == 3 * 12
    assert gt.meta.extra["version"] == "v1.0-trainval" and gt.meta.extra["split"] == "val"
    assert set(gt.frames["scene_name"]) <= set(nuscenes_tables.predefined_splits()["val"])
    assert np.isnan(gt.score).all() and gt.meta.box_frame == "global"


@pytest.mark.parametrize("json_impl", ["default", "stdlib"])
def test_serial_and_parallel_reads_agree(roots, monkeypatch, json_impl):
    spec, split = CASES["trainval-train-shuffled"]
    if json_impl == "stdlib":
        monkeypatch.setenv("FPEVAL_JSON", "stdlib")
    a = convert_tables(roots["trainval-train-shuffled"], spec.version, split, parallel=True)
    b = convert_tables(roots["trainval-train-shuffled"], spec.version, split, parallel=False, block_bytes=4096)
    for table in ("frames", "boxes", "sweeps", "racks"):
        for k, v in getattr(a, table).items():
            np.testing.assert_array_equal(v, getattr(b, table)[k], err_msg=k)
    assert a.num_boxes > 100 and a.sweep_offsets[-1] > 0


def test_sample_annotation_order_is_table_order(roots):
    spec, split = CASES["trainval-train-shuffled"]
    root = roots["trainval-train-shuffled"]
    gt = convert_tables(root, spec.version, split)
    anns = json.loads((root / spec.version / "sample_annotation.json").read_text())
    frame_of = {t: i for i, t in enumerate(gt.frame_id.tolist())}
    instance_cat = {r["token"]: r["category_token"] for r in json.loads((root / spec.version / "instance.json").read_text())}
    cat_name = {r["token"]: r["name"] for r in json.loads((root / spec.version / "category.json").read_text())}
    mapping = nuscenes_tables.detection_data()["category_to_detection_name"]
    expected = {}
    for a in anns:
        if a["sample_token"] in frame_of and cat_name[instance_cat[a["instance_token"]]] in mapping:
            expected.setdefault(frame_of[a["sample_token"]], []).append(a["translation"])
    for f in range(gt.num_frames):
        np.testing.assert_array_equal(gt.center[gt.frame_boxes(f)], np.array(expected.get(f, []), dtype=float).reshape(-1, 3))


def test_custom_split_order_and_no_version_check(roots):
    spec, _ = CASES["trainval-custom-split"]
    gt = convert_tables(roots["trainval-custom-split"], spec.version, "my_split")
    scenes = json.loads((roots["trainval-custom-split"] / spec.version / "scene.json").read_text())
    # samples come in sample-table order, whatever the order of the names in splits.json
    assert list(dict.fromkeys(gt.frames["scene_name"].tolist())) == [scenes[0]["name"], scenes[3]["name"]]
    assert gt.meta.extra["predefined_split"] is False


def test_record_blocks_match_json_load(tmp_path):
    records = [{"token": f"{i:032x}", "name": "a}b" if i == 7 else "x", "v": [i, 0.5]} for i in range(50)]
    for indent in (None, 0, 2):
        path = tmp_path / f"t{indent}.json"
        path.write_text(json.dumps(records, indent=indent))
        for block in (16, 100, 1 << 20):
            got = [r for b in iter_record_blocks(path, block) for r in b]
            assert got == records
    (tmp_path / "empty.json").write_text(" [ ] ")
    assert [r for b in iter_record_blocks(tmp_path / "empty.json", 4) for r in b] == []
    (tmp_path / "bad.json").write_text('[{"token": "a"}, {"token": ]')
    with pytest.raises(InputError, match=r"bad\.json.*not valid JSON"):
        list(iter_record_blocks(tmp_path / "bad.json", 8))
    (tmp_path / "obj.json").write_text('{"token": "a"}')
    with pytest.raises(InputError, match="JSON list"):
        list(iter_record_blocks(tmp_path / "obj.json", 8))


def test_field_filter_selects_exactly_what_a_full_parse_selects(tmp_path):
    from fpeval.converters.nuscenes_tables import FieldFilter

    rng = np.random.default_rng(1)
    samples = [f"s{i:03d}" for i in range(40)]
    records = []
    for i in range(3000):
        rec = {"token": f"{i:032x}", "sample_token": str(rng.choice(samples)), "translation": [float(i), 0.5, -1.0],
               "note": "plain"}
        if i in (1500, 2999):
            rec["note"] = "has } and { inside"  # breaks the text-level record split: full parse of that block
        if i == 700:
            rec["note"] = 'escaped \\"sample_token\\": \\"s000\\"'
        records.append(rec)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(records, indent=0))
    for wanted_n in (3, 30):  # few selected (text path) and most selected (full parse)
        wanted = set(samples[:wanted_n])
        expected = [r for r in records if r["sample_token"] in wanted]
        for block in (2000, 20000, 1 << 20):
            flt = FieldFilter(path, {"sample_token": wanted}, known={"sample_token": (set(samples), "sample")})
            got = [r for b in iter_record_blocks(path, block, select=flt) for r in b]
            assert got == expected
            assert flt.records_seen == len(records)
    records[2000]["sample_token"] = "nope"
    path.write_text(json.dumps(records))
    flt = FieldFilter(path, {"sample_token": {"s001"}}, known={"sample_token": (set(samples), "sample")}, what="annotation")
    with pytest.raises(InputError, match=f"annotation {2000:032x} has unknown sample_token 'nope'"):
        list(iter_record_blocks(path, 5000, select=flt))


def test_quaternion_yaw_in_blocks_gives_the_same_bits(monkeypatch):
    from fpeval import quaternion

    q = np.random.default_rng(3).normal(size=(1001, 4))
    whole = quaternion.quaternion_yaw(q)
    monkeypatch.setattr(quaternion, "YAW_BLOCK", 64)
    assert quaternion.quaternion_yaw(q).tobytes() == whole.tobytes()
    v = np.matmul(quaternion.rotation_matrices(q), np.array([1.0, 0.0, 0.0]))
    assert np.arctan2(v[:, 1], v[:, 0]).tobytes() == whole.tobytes()


def test_quaternion_yaw_matches_closed_form():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = unit.T
    closed = np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    np.testing.assert_allclose(quaternion_yaw(q), closed, atol=1e-12)
    np.testing.assert_allclose(quaternion_yaw(-q), closed, atol=1e-12)  # q and -q are the same rotation


def _copy_root(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage", ["missing_table", "bad_json", "unknown_instance", "no_field", "unknown_ego_pose"])
def test_bad_tables_give_one_line_errors(damage, roots, tmp_path):
    spec, split = CASES["trainval-val"]
    root = _copy_root(roots["trainval-val"], tmp_path / "root")
    tables = root / spec.version
    if damage == "missing_table":
        (tables / "ego_pose.json").unlink()
        frags = ("ego_pose.json", "missing table")
    elif damage == "bad_json":
        (tables / "sample.json").write_text((tables / "sample.json").read_text()[:-20])
        frags = ("sample.json", "not valid JSON")
    elif damage == "unknown_ego_pose":  # found by the worker process reading sample_data / ego_pose
        sds = json.loads((tables / "sample_data.json").read_text())
        key = next(d for d in sds if d["is_key_frame"])
        key["ego_pose_token"] = "e" * 32
        (tables / "sample_data.json").write_text(json.dumps(sds))
        frags = ("sample_data.json", key["token"], "e" * 32)
    else:
        anns = json.loads((tables / "sample_annotation.json").read_text())
        target = next(a for a in anns if a["sample_token"] in {s["token"] for s in json.loads((tables / "sample.json").read_text())[:5]})
        if damage == "unknown_instance":
            target["instance_token"] = "f" * 32
            frags = ("sample_annotation.json", target["token"], "f" * 32)
        else:
            del target["rotation"]
            frags = ("sample_annotation.json", target["token"], "'rotation'")
        (tables / "sample_annotation.json").write_text(json.dumps(anns))
    proc = run_cli("convert", "nuscenes", root, "--version", spec.version, "--split", split, "-o", tmp_path / "gt.npz")
    assert_one_line_error(proc, *frags)
    assert not (tmp_path / "gt.npz").exists()


def test_split_errors(roots):
    spec, _ = CASES["trainval-val"]
    with pytest.raises(InputError, match="needs a \\*mini version"):
        convert_tables(roots["trainval-val"], spec.version, "mini_val")
    with pytest.raises(InputError, match="not predefined"):
        convert_tables(roots["trainval-val"], spec.version, "nope")


# ---- results JSON ----------------------------------------------------------------------------
def _results(gt, **kw) -> dict:
    return synthetic_results(gt, ResultsSpec(**kw))


def test_results_round_trip_is_byte_identical(val_gt, tmp_path):
    dataset.save(val_gt, tmp_path / "gt.npz")
    doc = _results(val_gt, num_pts="some", nan_velocity=0.2, seed=3)
    doc["meta"] = {"use_lidar": True, "use_camera": False, "use_radar": False, "use_map": False, "use_external": True}
    write_results(tmp_path / "r.json", doc)
    proc = run_cli("convert", "nuscenes-results", tmp_path / "r.json", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "p.npz")
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("export", "nuscenes", tmp_path / "p.npz", "-o", tmp_path / "back.json")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "back.json").read_bytes() == (tmp_path / "r.json").read_bytes()
    preds = dataset.load(tmp_path / "p.npz")
    # (frame order, box order) is the results file's (key order, list order)
    assert preds.frame_id.tolist() == list(doc["results"])
    first = doc["results"][preds.frame_id[0]]
    np.testing.assert_array_equal(preds.score[: len(first)], [b["detection_score"] for b in first])
    assert preds.boxes["num_points_given"].any() and not preds.boxes["num_points_given"].all()
    assert np.isnan(preds.boxes["velocity"]).any()
    assert preds.meta.extra["results_meta"]["use_external"] is True


def test_results_defaults_and_lenient_devkit_rules(val_gt, tmp_path):
    doc = _results(val_gt, seed=1)
    tok = next(t for t, boxes in doc["results"].items() if len(boxes) >= 3)
    boxes = doc["results"][tok]
    del boxes[0]["detection_score"]  # -> -1.0
    boxes[1]["detection_score"] = 0.25
    boxes[2]["velocity"] = [float("nan"), float("nan")]
    boxes[2]["ego_translation"] = [1.0, 2.0, 3.0]  # checked, then ignored
    doc["results"][tok] = boxes
    write_results(tmp_path / "r.json", doc)
    preds = nuscenes_results.read_results(tmp_path / "r.json", val_gt)
    f = preds.frame_index()[tok]
    s = preds.frame_boxes(f)
    np.testing.assert_array_equal(preds.score[s][:2], [-1.0, 0.25])
    assert np.isnan(preds.boxes["velocity"][s][2]).all()
    np.testing.assert_array_equal(preds.yaw, quaternion_yaw(preds.boxes["rotation"]))


def test_scores_outside_the_unit_interval_are_scored_as_the_devkit_does_with_a_warning(val_gt, tmp_path):
    """The devkit ranks any finite score (the parity suite has negative ones), so fpeval keeps
    them; a real detector's scores are probabilities, so the run says so on stderr."""
    dataset.save(val_gt, tmp_path / "gt.npz")
    doc = _results(val_gt, seed=5)
    tok = next(t for t, boxes in doc["results"].items() if len(boxes) >= 2)
    doc["results"][tok][0]["detection_score"] = -0.5
    doc["results"][tok][1]["detection_score"] = 1e300
    write_results(tmp_path / "r.json", doc)
    proc = run_cli("score", tmp_path / "r.json", tmp_path / "gt.npz", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "warning: 2 of " in proc.stderr and "outside [0, 1] (min -0.5, max 1e+300;" in proc.stderr
    assert json.loads(proc.stdout)["nd_score"] > 0
    doc["results"][tok][0]["detection_score"] = 0.5
    doc["results"][tok][1]["detection_score"] = 0.25
    write_results(tmp_path / "r.json", doc)
    proc = run_cli("score", tmp_path / "r.json", tmp_path / "gt.npz", "--json")
    assert proc.returncode == 0 and "outside [0, 1]" not in proc.stderr


def test_custom_split_results_take_split_order_and_ignore_extras(roots, tmp_path):
    spec, _ = CASES["trainval-custom-split"]
    gt = convert_tables(roots["trainval-custom-split"], spec.version, "my_split")
    doc = _results(gt, seed=2, shuffle_samples=True)
    doc["results"]["not-a-sample"] = []
    write_results(tmp_path / "r.json", doc)
    preds = nuscenes_results.read_results(tmp_path / "r.json", gt)
    assert preds.frame_id.tolist() == gt.frame_id.tolist()  # devkit: {t: results[t] for t in split samples}


@pytest.mark.parametrize("problem", ["missing_sample", "extra_sample", "unknown_name", "unknown_attribute", "score_text",
                                     "score_nan", "nan_translation", "501_boxes", "short_size", "no_results", "missing_field"])
def test_bad_results_give_one_line_errors(problem, val_gt, tmp_path):
    dataset.save(val_gt, tmp_path / "gt.npz")
    doc = _results(val_gt, seed=4, false_positives=2)
    tok = next(t for t, boxes in doc["results"].items() if len(boxes) >= 3)
    box = doc["results"][tok][2]
    frags: tuple[str, ...] = (tok, "box 2")
    if problem == "missing_sample":
        del doc["results"][tok]
        frags = (tok, "missing", "--allow-missing-samples")
    elif problem == "extra_sample":
        doc["results"]["e" * 32] = []
        frags = ("e" * 32, "not in the ground truth")
    elif problem == "unknown_name":
        box["detection_name"] = "tram"
        frags += ("tram",)
    elif problem == "unknown_attribute":
        box["attribute_name"] = "vehicle.flying"
        frags += ("vehicle.flying",)
    elif problem == "score_text":
        box["detection_score"] = "high"
        frags += ("detection_score", "high")
    elif problem == "score_nan":
        box["detection_score"] = float("nan")
        frags += ("detection_score",)
    elif problem == "nan_translation":
        box["translation"][1] = float("nan")
        frags += ("translation", "NaN")
    elif problem == "501_boxes":
        doc["results"][tok] = [dict(box) for _ in range(501)]
        frags = (tok, "501 boxes", "500")
    elif problem == "short_size":
        box["size"] = [1.0, 2.0]
        frags += ("size", "3 numbers")
    elif problem == "no_results":
        doc = {"meta": doc["meta"]}
        frags = ("results",)
    elif problem == "missing_field":
        del box["rotation"]
        frags += ("rotation",)
    write_results(tmp_path / "r.json", doc)
    proc = run_cli("convert", "nuscenes-results", tmp_path / "r.json", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "p.npz")
    assert_one_line_error(proc, "r.json", *frags)
    assert not (tmp_path / "p.npz").exists()


def test_allow_missing_samples_and_export_fills_them(val_gt, tmp_path):
    dataset.save(val_gt, tmp_path / "gt.npz")
    doc = _results(val_gt, seed=5)
    dropped = list(doc["results"])[:4]
    for t in dropped:
        del doc["results"][t]
    write_results(tmp_path / "r.json", doc)
    proc = run_cli("convert", "nuscenes-results", tmp_path / "r.json", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "p.npz",
                   "--allow-missing-samples")
    assert proc.returncode == 0, proc.stderr
    preds = dataset.load(tmp_path / "p.npz")
    assert preds.num_frames == val_gt.num_frames - 4 and preds.meta.extra["missing_samples"] == 4
    proc = run_cli("export", "nuscenes", tmp_path / "p.npz", "--gt", tmp_path / "gt.npz", "-o", tmp_path / "full.json")
    assert proc.returncode == 0, proc.stderr
    full = json.loads((tmp_path / "full.json").read_text())
    assert set(full["results"]) == set(val_gt.frame_id.tolist())
    assert all(full["results"][t] == [] for t in dropped)


def test_export_refuses_more_than_500_boxes(val_gt, tmp_path):
    preds = nuscenes_results.read_results(_write(tmp_path, _results(val_gt, seed=6)), val_gt)
    # repeat every box of frame 0 forty times
    rows = np.repeat(np.arange(preds.num_boxes), np.where(preds.box_frame_index() == 0, 40, 1))
    grown = dataset.make_dataset(preds.meta, frames=preds.frames, boxes={k: v[rows] for k, v in preds.boxes.items()},
                                 box_frame=preds.box_frame_index()[rows])
    assert np.diff(grown.frame_offsets)[0] > 500
    with pytest.raises(InputError, match="at most 500"):
        nuscenes_results.results_document(grown)


def _write(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / "r.json"
    write_results(path, doc)
    return path


def test_generator_is_deterministic(tmp_path):
    spec = NuScenesSpec(version="v1.0-mini", scenes={"mini_val": 1}, samples_per_scene=3, seed=9, write_points=True,
                        points_per_cloud=10)
    a = write_dataroot(tmp_path / "a", spec)
    b = write_dataroot(tmp_path / "b", spec)
    assert a == b and a["points_files"] == a["sample_data"]
    for name in ("sample_annotation", "ego_pose"):
        assert (tmp_path / "a" / "v1.0-mini" / f"{name}.json").read_bytes() == (tmp_path / "b" / "v1.0-mini" / f"{name}.json").read_bytes()
    gt = convert_tables(tmp_path / "a", "v1.0-mini", "mini_val")
    pts = np.fromfile(tmp_path / "a" / gt.frames["lidar_path"][0], dtype=np.float32).reshape(-1, 5)
    assert pts.shape == (10, 5)
    assert math.isfinite(float(pts.sum()))


def test_demo_step_round_trips(tmp_path):
    from fpeval.demo import STEPS
    from fpeval.demo.nuscenes_convert import step_nuscenes_convert

    assert step_nuscenes_convert in STEPS
    section = step_nuscenes_convert(tmp_path)
    assert section.metrics["lossless_export"] is True
    gt = dataset.load(section.files["nuscenes_gt"])
    assert gt.num_boxes == section.metrics["gt_boxes"] > 0


def test_results_reader_layouts(val_gt, tmp_path):
    """Odd but valid layouts read the same as the plain one (structural scan or whole-file parse)."""
    doc = _results(val_gt, seed=8, nan_velocity=0.3)
    ref = nuscenes_results.read_results(_write(tmp_path, doc), val_gt)
    tok = next(t for t, boxes in doc["results"].items() if boxes)
    weird = json.loads(json.dumps(doc))
    weird["results"][tok][0]["note"] = 'a}] "tricky" {['  # an extra field: ignored, but it fools the scan
    variants = {
        "meta_last": {"results": doc["results"], "meta": doc["meta"]},
        "indented": doc,
        "weird_token": weird,
        "escaped_meta": {"meta": {"note": 'x"}]\\\\', **doc["meta"]}, "results": doc["results"]},
    }
    for name, variant in variants.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(variant, indent=1 if name == "indented" else None))
        got = nuscenes_results.read_results(path, val_gt)
        assert got.frame_id.tolist() == ref.frame_id.tolist(), name
        for k, v in ref.boxes.items():
            np.testing.assert_array_equal(got.boxes[k], v, err_msg=f"{name} {k}")
    assert np.isnan(ref.boxes["velocity"]).any()


def test_results_against_non_nuscenes_gt_names_the_gt_file(tmp_path):
    from fpeval import dataset
    from fpeval.synthetic import SceneSpec, synthetic_ground_truth

    waymo_gt = tmp_path / "waymo_gt.npz"
    dataset.save(synthetic_ground_truth(SceneSpec(frames=2, gt_per_frame=3)), waymo_gt)
    results = tmp_path / "r.json"
    results.write_text('{"meta": {}, "results": {}}')
    proc = run_cli("convert", "nuscenes-results", results, "--gt", waymo_gt, "-o", tmp_path / "p.npz")
    assert_one_line_error(proc, f"{waymo_gt}: meta: ", "nuScenes GT file", "got waymo gt")
    assert not (tmp_path / "p.npz").exists()


# ---- strict reading (issue 12): what the devkit coerces or drops silently is an error here ----
STRICT = {
    "string_translation": (lambda doc, tok, box: box.update(translation=["1", "2", "3"]), ("box 2", "'translation' must be 3 numbers", '"1"')),
    "bool_size": (lambda doc, tok, box: box.update(size=[True, 1.0, 1.0]), ("box 2", "'size' must be 3 numbers")),
    "string_score": (lambda doc, tok, box: box.update(detection_score="0.25"), ("box 2", "'detection_score' must be a finite number", '"0.25"')),
    "string_nan_velocity": (lambda doc, tok, box: box.update(velocity=["NaN", 0]), ("box 2", "'velocity' must be 2 numbers", '"NaN"')),
    "null_num_pts": (lambda doc, tok, box: box.update(num_pts=None), ("box 2", "'num_pts' is not an integer")),
    "foreign_sample_token": (lambda doc, tok, box: box.update(sample_token="f" * 32), ("box 2", "'sample_token' is", "not its results key")),
    "meta_list": (lambda doc, tok, box: doc.update(meta=[]), ("meta: ", "must be a JSON object, got a list")),
    "duplicate_token": (None, ("results: ", "appears more than once")),
}


def _strict_file(val_gt, tmp_path, problem) -> tuple[Path, tuple[str, ...], str]:
    doc = _results(val_gt, seed=4, false_positives=2)
    tok = next(t for t, boxes in doc["results"].items() if len(boxes) >= 3)
    damage, frags = STRICT[problem]
    if damage is not None:
        damage(doc, tok, doc["results"][tok][2])
    text = json.dumps(doc)
    if problem == "duplicate_token":  # an earlier copy of a later sample: json.loads would keep the last silently
        last = list(doc["results"])[-1]
        text = text.replace('"results": {', f'"results": {{"{last}": {json.dumps(doc["results"][last][:1])}, ', 1)
        frags = (*frags, last)
    elif damage is not None and problem != "meta_list":
        frags = (tok, *frags)
    path = tmp_path / "r.json"
    path.write_text(text)
    return path, frags, tok


@pytest.mark.parametrize("verb", ["convert", "score"])
@pytest.mark.parametrize("problem", list(STRICT))
def test_results_are_read_strictly(problem, verb, val_gt, tmp_path):
    dataset.save(val_gt, tmp_path / "gt.npz")
    path, frags, _ = _strict_file(val_gt, tmp_path, problem)
    if verb == "convert":
        proc = run_cli("convert", "nuscenes-results", path, "--gt", tmp_path / "gt.npz", "-o", tmp_path / "p.npz")
    else:
        proc = run_cli("score", path, tmp_path / "gt.npz", "--json")
    assert_one_line_error(proc, "r.json", *frags)
    assert "np.float64" not in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "p.npz").exists() and not (tmp_path / "p.json").exists()


@pytest.mark.parametrize("problem", list(STRICT))
def test_strict_rules_hold_on_every_decoder(problem, val_gt, tmp_path, monkeypatch):
    """The checking decoder, the whole-file parse and (if installed) the fast one refuse alike."""
    path, frags, _ = _strict_file(val_gt, tmp_path, problem)
    messages = []
    for mode in ("default", "stdlib", "whole", "msgspec"):
        monkeypatch.setenv("FPEVAL_JSON", mode if mode in ("stdlib", "msgspec") else "")
        with pytest.raises(InputError) as err:
            if mode == "whole":
                nuscenes_results._read_results_whole(path, val_gt, False)
            else:
                nuscenes_results.read_results(path, val_gt)
        messages.append(str(err.value))
    for m in messages:
        assert all(f in m for f in frags if f != "r.json"), (m, frags)
    assert messages[0] == messages[1] == messages[3]


def _same_dataset(a: dataset.Dataset, b: dataset.Dataset) -> None:
    assert a.frame_id.tolist() == b.frame_id.tolist()
    np.testing.assert_array_equal(a.frame_offsets, b.frame_offsets)
    assert set(a.boxes) == set(b.boxes) and set(a.frames) == set(b.frames)
    for k, v in a.boxes.items():
        assert v.dtype == b.boxes[k].dtype, k
        np.testing.assert_array_equal(v, b.boxes[k], err_msg=k)
    for k, v in a.frames.items():
        np.testing.assert_array_equal(v, b.frames[k], err_msg=k)
    assert a.meta == b.meta


def test_fast_decoder_and_fallback_give_identical_datasets(val_gt, tmp_path, monkeypatch):
    pytest.importorskip("msgspec")
    doc = _results(val_gt, seed=11, num_pts="some", nan_velocity=0.3, false_positives=5)
    tok = next(t for t, boxes in doc["results"].items() if len(boxes) >= 3)
    del doc["results"][tok][0]["detection_score"]  # -> -1.0
    doc["results"][tok][1]["ego_translation"] = [1.0, 2.0, 3.0]
    doc["results"][tok][2]["detection_score"] = 1  # an integer is a number
    path = _write(tmp_path, doc)  # json.dumps: the NaN token for NaN velocity, as the devkit writes
    assert b"NaN" in path.read_bytes()
    calls = []
    real = nuscenes_results._box_columns
    monkeypatch.setattr(nuscenes_results, "_box_columns", lambda *a: calls.append(1) or real(*a))
    scanned = []
    real_scan = nuscenes_results.scan_groups
    monkeypatch.setattr(nuscenes_results, "scan_groups", lambda *a: scanned.append(real_scan(*a)) or scanned[-1])
    monkeypatch.setattr(nuscenes_results, "BATCH_BYTES", 20_000)  # many batches (msgspec)
    monkeypatch.setattr(nuscenes_results, "SCAN_BATCH_BYTES", 20_000)  # many batches (column scanner)
    fast = nuscenes_results.read_results(path, val_gt)
    assert not calls, "the fast decoder fell back on a valid file"
    assert len(scanned) > 3 and all(got is not None for got in scanned), "the column scanner refused a valid batch"
    monkeypatch.setenv("FPEVAL_JSON", "msgspec")
    typed = nuscenes_results.read_results(path, val_gt)
    assert not calls
    monkeypatch.setenv("FPEVAL_JSON", "stdlib")
    checked = nuscenes_results.read_results(path, val_gt)
    assert calls
    whole = nuscenes_results._read_results_whole(path, val_gt, False)
    _same_dataset(fast, typed)
    _same_dataset(fast, checked)
    _same_dataset(fast, whole)
    assert np.isnan(fast.boxes["velocity"]).any() and fast.boxes["num_points_given"].any()
    assert fast.score[fast.frame_boxes(fast.frame_index()[tok])][:3].tolist() == [-1.0, doc["results"][tok][1]["detection_score"], 1.0]
