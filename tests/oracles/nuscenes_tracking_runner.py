"""Oracle runner (nuscenes-tracking venv: nuscenes-devkit 1.2.0, motmetrics 1.4.0, pandas 1.5):
the official TrackingEval on a batch of cases.

Usage: python nuscenes_tracking_runner.py CASES.json OUT.json

CASES.json: a list of {"name", "dataroot", "version", "eval_set", "result_path"}. OUT.json:
{name: {"summary": metrics_summary (with meta), "details": metric_data_list, "seconds"} or
{"error": "ExceptionType: message"}}. NaN is written as the token NaN. Run only by tests and
bench/nuscenes_tracking.py, in a subprocess, with the oracle venv's Python.
"""

import json
import os
import sys
import tempfile
import time


def main(cases_path: str, out_path: str) -> None:
    import warnings

    warnings.showwarning = lambda *args, **kwargs: None  # the devkit turns DeprecationWarnings back on
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    with open(cases_path) as f:
        cases = json.load(f)
    out = {}
    for case in cases:
        cfg = config_factory("tracking_nips_2019")
        with tempfile.TemporaryDirectory() as tmp:
            try:
                t0 = time.time()
                ev = TrackingEval(config=cfg, result_path=case["result_path"], eval_set=case["eval_set"],
                                  output_dir=os.path.join(tmp, "out"), nusc_version=case["version"],
                                  nusc_dataroot=case["dataroot"], verbose=False)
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
