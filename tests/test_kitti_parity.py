"""fpeval's KITTI metric in legacy mode against mmdetection3d 1.4.0's kitti_utils/eval.py.

The oracle (kitti venv) runs the port's numba code, its numba.cuda rotated IoU under the CUDA
simulator; every AP (2D, BEV, 3D, AOS; R11 and R40; three classes, three difficulties, both
overlap sets) must be equal, not close. The quick case runs in the default tier; the sweep
over more seeds and larger frames is slow (the simulator runs one Python thread per box).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from fpeval.metrics.kitti import evaluate_boxes, load_config
from fpeval.metrics.kitti.legacy_iou import legacy_pairs
from tests.kitti_cases import make_case, write_oracle_cases
from tests.oracles import oracle_python, run_oracle

pytestmark = pytest.mark.oracle

CFG = load_config()
KEYS = {"bbox": "bbox", "bev": "bev", "3d": "3d", "aos": "aos"}


def _compare(name, gt, dt, theirs):
    assert "error" not in theirs, theirs
    ours = evaluate_boxes(gt, dt, CFG, "legacy")
    assert ours.compute_aos == theirs["compute_aos"]
    checked = 0
    for metric in KEYS:
        for which, key in (("AP_R11", "mAP11"), ("AP_R40", "mAP40")):
            ref = theirs[f"{key}_{metric}"]
            if ref is None:
                assert metric == "aos" and not ours.compute_aos
                continue
            for ci, cls in enumerate(CFG.classes):
                for di, diff in enumerate(CFG.difficulties):
                    for si, oset in enumerate(CFG.overlap_sets):
                        got = ours.ap[(metric, cls, oset, diff)][which]
                        assert got == ref[ci][di][si], (name, metric, which, cls, diff, oset, got, ref[ci][di][si])
                        checked += 1
    return checked, ours


def _run(tmp_path, cases):
    oracle_python("kitti")
    path = tmp_path / "cases.npz"
    write_oracle_cases(path, cases)
    run_oracle("kitti", "kitti_eval_runner.py", path, tmp_path / "out.json")
    return json.loads((tmp_path / "out.json").read_text())


def test_legacy_parity_quick(tmp_path):
    cases = {"quick": make_case(11, frames=5, gt_per_frame=8, fp_per_frame=5)}
    out = _run(tmp_path, cases)
    checked, ours = _compare("quick", *cases["quick"], out["quick"])
    assert checked == 4 * 2 * 3 * 3 * 2
    # the case is not trivial: some AP is strictly between 0 and 100
    values = [v["AP_R40"] for v in ours.ap.values()]
    assert any(0 < v < 100 for v in values)


@pytest.mark.slow
def test_legacy_parity_sweep(tmp_path):
    cases = {f"seed{s}": make_case(s, frames=10, gt_per_frame=12, fp_per_frame=8, dont_care=3) for s in range(6)}
    # one case without alpha in the detections (no AOS), one without DontCare
    gt, dt = cases["seed1"]
    dt.alpha[:] = -10.0
    cases["nodc"] = make_case(99, frames=6, dont_care=0)
    # the first GT box is a DontCare region (alpha -10): the port's AOS test looks further
    for seed in range(7, 40):
        gt, dt = make_case(seed, frames=6, dont_care=2)
        s, e = gt.offsets[0], gt.offsets[1]
        dc = np.flatnonzero(gt.names[s:e] == "DontCare")
        if len(dc):
            break
    order = np.concatenate([[dc[0]], np.delete(np.arange(e - s), dc[0])]) + s
    for arr in (gt.names, gt.bbox, gt.alpha, gt.cam, gt.truncated, gt.occluded):
        arr[s:e] = arr[order]
    cases["dcfirst"] = (gt, dt)
    out = _run(tmp_path, cases)
    for name, (gt, dt) in cases.items():
        _compare(name, gt, dt, out[name])


@pytest.mark.slow
def test_legacy_iou_bit_identical(tmp_path):
    """The float32 kernel equals the port's on random, near-identical and identical boxes."""
    oracle_python("kitti")
    rng = np.random.default_rng(5)
    n = 48
    boxes = np.zeros((n, 5), np.float32)
    boxes[:, 0] = rng.uniform(-5, 5, n)
    boxes[:, 1] = rng.uniform(5, 15, n)
    boxes[:, 2] = rng.uniform(1, 5, n)
    boxes[:, 3] = rng.uniform(0.5, 2, n)
    boxes[:, 4] = rng.uniform(-3.2, 3.2, n)
    q = boxes[:32].copy()
    q[:16] += rng.normal(0, 0.3, (16, 5)).astype(np.float32)
    q[24:28, 4] = boxes[24:28, 4] = 0.0
    q[28:32, 4] = boxes[28:32, 4] = np.float32(np.pi / 2)
    np.savez(tmp_path / "iou.npz", cases=np.array(["a"]), **{"a/boxes": boxes, "a/qboxes": q})
    run_oracle("kitti", "kitti_eval_runner.py", tmp_path / "iou.npz", tmp_path / "iou.json", "--iou-only")
    theirs = json.loads((tmp_path / "iou.json").read_text())["a"]
    d, g = np.meshgrid(np.arange(n), np.arange(len(q)), indexing="ij")
    for criterion in (-1, 2):
        ref = np.array(theirs[str(criterion)])
        ours = legacy_pairs(boxes, q, d.ravel(), g.ravel(), criterion).astype(np.float64).reshape(ref.shape)
        np.testing.assert_array_equal(ours, ref)
    # the port's identical-box fault is reproduced: an identical box is not an IoU of 1
    same = np.array(theirs["-1"])[np.arange(16, 32), np.arange(16, 32)]
    assert (same < 0.99).any()
