"""Oracle runner (kitti venv): mmdetection3d 1.4.0's KITTI eval (kitti_utils/eval.py) on cases.

Usage: python kitti_eval_runner.py CASES.npz OUT.json [--iou-only]

CASES.npz holds, per case NAME, flat arrays ``NAME/gt_offsets``, ``NAME/gt_name``,
``NAME/gt_truncated``, ``NAME/gt_occluded``, ``NAME/gt_alpha``, ``NAME/gt_bbox``,
``NAME/gt_dimensions`` (l, h, w as mmdet3d's annos), ``NAME/gt_location``,
``NAME/gt_rotation_y`` and the same ``dt_*`` plus ``dt_score``; ``cases`` lists the names.
The annos dicts are built from them and ``do_eval`` runs with the two overlap sets
``kitti_eval`` uses, for Car / Pedestrian / Cyclist, AOS when ``kitti_eval`` would compute it.
OUT.json: {name: {"mAP11_bbox": [class][difficulty][overlap], ..., "mAP40_aos": ... or null,
"compute_aos": bool, "seconds": float}} or {"error": "..."}.

With ``--iou-only`` each case is instead ``NAME/boxes`` (N, 5) and ``NAME/qboxes`` (K, 5)
float32 and OUT.json holds ``rotate_iou_gpu_eval(boxes, qboxes, criterion)`` for criteria
-1 and 2 as lists.

eval.py and rotate_iou.py are loaded by file path as a package of their own (mmdet3d's
``__init__`` imports mmcv); the numba.cuda kernel runs under the CUDA simulator
(NUMBA_ENABLE_CUDASIM=1, set here before numba is imported). Run only by tests, in a
subprocess, with the oracle venv's Python.
"""

import os

os.environ["NUMBA_ENABLE_CUDASIM"] = "1"

import importlib.util  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402


def load_kitti_utils():
    spec = importlib.util.find_spec("mmdet3d")  # finds the folder without running its __init__
    folder = Path(spec.origin).parent / "evaluation" / "functional" / "kitti_utils"
    pkg_spec = importlib.util.spec_from_file_location(
        "kitti_utils", folder / "__init__.py", submodule_search_locations=[str(folder)])
    pkg = importlib.util.module_from_spec(pkg_spec)
    sys.modules["kitti_utils"] = pkg
    pkg_spec.loader.exec_module(pkg)
    import kitti_utils.eval as ev
    import kitti_utils.rotate_iou as ri

    return ev, ri


def annos(data, name, side):
    off = data[f"{name}/{side}_offsets"]
    out = []
    for f in range(len(off) - 1):
        s, e = int(off[f]), int(off[f + 1])
        a = {
            "name": data[f"{name}/{side}_name"][s:e].astype(str),
            "truncated": data[f"{name}/{side}_truncated"][s:e].astype(np.float64),
            "occluded": data[f"{name}/{side}_occluded"][s:e].astype(np.int64),
            "alpha": data[f"{name}/{side}_alpha"][s:e].astype(np.float64),
            "bbox": data[f"{name}/{side}_bbox"][s:e].astype(np.float64).reshape(-1, 4),
            "dimensions": data[f"{name}/{side}_dimensions"][s:e].astype(np.float64).reshape(-1, 3),
            "location": data[f"{name}/{side}_location"][s:e].astype(np.float64).reshape(-1, 3),
            "rotation_y": data[f"{name}/{side}_rotation_y"][s:e].astype(np.float64),
        }
        if side == "dt":
            a["score"] = data[f"{name}/dt_score"][s:e].astype(np.float64)
        out.append(a)
    return out


def run_eval(ev, data, name):
    gt = annos(data, name, "gt")
    dt = annos(data, name, "dt")
    # kitti_eval's overlap sets and class indices (Car, Pedestrian, Cyclist)
    overlap_0_7 = np.array([[0.7, 0.5, 0.5, 0.7, 0.5]] * 3)
    overlap_0_5 = np.array([[0.7, 0.5, 0.5, 0.7, 0.5], [0.5, 0.25, 0.25, 0.5, 0.25], [0.5, 0.25, 0.25, 0.5, 0.25]])
    min_overlaps = np.stack([overlap_0_7, overlap_0_5], axis=0)[:, :, [0, 1, 2]]
    pred_alpha = any(a["alpha"][a["alpha"] != -10].shape[0] != 0 for a in dt)
    valid_alpha_gt = False
    for a in gt:
        if a["alpha"][0] != -10:  # as kitti_eval: an empty first frame raises here
            valid_alpha_gt = True
            break
    compute_aos = pred_alpha and valid_alpha_gt
    eval_types = ["bbox", "bev", "3d"] + (["aos"] if compute_aos else [])
    t0 = time.perf_counter()
    res = ev.do_eval(gt, dt, [0, 1, 2], min_overlaps, eval_types)
    keys = ["mAP11_bbox", "mAP11_bev", "mAP11_3d", "mAP11_aos", "mAP40_bbox", "mAP40_bev", "mAP40_3d", "mAP40_aos"]
    out = {k: (None if v is None else np.asarray(v).tolist()) for k, v in zip(keys, res, strict=False)}
    out["compute_aos"] = compute_aos
    out["seconds"] = time.perf_counter() - t0
    return out


def main(cases_path, out_path, iou_only=False):
    ev, ri = load_kitti_utils()
    data = np.load(cases_path, allow_pickle=False)
    out = {}
    for name in data["cases"].tolist():
        try:
            if iou_only:
                boxes, qboxes = data[f"{name}/boxes"], data[f"{name}/qboxes"]
                out[name] = {str(c): ri.rotate_iou_gpu_eval(boxes, qboxes, c).astype(np.float64).tolist()
                             for c in (-1, 2)}
            else:
                out[name] = run_eval(ev, data, name)
        except Exception as exc:  # reported per case, the test decides
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
    with open(out_path, "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], "--iou-only" in sys.argv[3:])
