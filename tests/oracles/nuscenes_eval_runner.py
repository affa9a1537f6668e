"""Oracle runner (nuscenes-devkit 1.2.0 venv): official DetectionEval on a batch of cases.

Usage: python nuscenes_eval_runner.py CASES.json OUT.json

CASES.json: a list of {"name", "dataroot", "version", "eval_set", "result_path",
"config_path" (optional, "" = detection_cvpr_2019)}. One ``NuScenes`` table load per
(dataroot, version) serves every case on it, so several cases share the import and load cost.
OUT.json: {name: {"summary": metrics_summary (with meta), "details": metric_data_list} or
{"error": "ExceptionType: message"}}. NaN is written as the token NaN (Python's json reads it).
Run only by tests, in a subprocess, with the oracle venv's Python.
"""

import json
import os
import sys
import tempfile
import time


def main(cases_path: str, out_path: str) -> None:
    from nuscenes import NuScenes
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionConfig
    from nuscenes.eval.detection.evaluate import DetectionEval

    with open(cases_path) as f:
        cases = json.load(f)
    tables = {}
    out = {}
    for case in cases:
        key = (case["dataroot"], case["version"])
        if key not in tables:
            tables[key] = NuScenes(version=case["version"], dataroot=case["dataroot"], verbose=False)
        nusc = tables[key]
        if case.get("config_path"):
            with open(case["config_path"]) as f:
                cfg = DetectionConfig.deserialize(json.load(f))
        else:
            cfg = config_factory("detection_cvpr_2019")
        with tempfile.TemporaryDirectory() as tmp:
            try:
                t0 = time.time()
                ev = DetectionEval(nusc, config=cfg, result_path=case["result_path"], eval_set=case["eval_set"],
                                   output_dir=os.path.join(tmp, "out"), verbose=False)
                metrics, md_list = ev.evaluate()
                summary = metrics.serialize()
                summary["meta"] = ev.meta.copy()
                out[case["name"]] = {"summary": summary, "details": md_list.serialize(), "seconds": time.time() - t0}
            except Exception as exc:  # the devkit's own validation errors are results too
                out[case["name"]] = {"error": f"{type(exc).__name__}: {exc}"}
    with open(out_path, "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
