"""fpeval's nuScenes tracking metric against the devkit 1.2.0 TrackingEval (motmetrics 1.4.0,
pandas 1.5; oracle venv ``nuscenes-tracking``, one subprocess per fixture).

Generated scenes exercise: GT holes (zero-point and out-of-range boxes, interpolated back),
predicted tracks with holes (interpolated, scores interpolated), ID switches and swaps,
fragmentations, spurious tracks (some of classes without GT), score ties (thresholds repeated),
integer tracking ids, shuffled sample order, and the full pipeline (detections -> fpeval track ->
export -> both metrics). Every metric, per class and mean, within 1e-9 or equal (NaN = NaN);
every curve of metrics_details.json too.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fpeval.converters.nuscenes_tables import convert_tables
from fpeval.converters.nuscenes_tracking_results import read_tracking_results, tracking_document
from fpeval.metrics.nuscenes_tracking import evaluate
from fpeval.synthetic_nuscenes import (
    NuScenesSpec,
    ResultsSpec,
    TrackingResultsSpec,
    synthetic_results,
    synthetic_tracking_results,
    write_dataroot,
)
from fpeval.tracking.nuscenes import track
from tests.oracles import oracle_python, run_oracle

pytestmark = pytest.mark.oracle

QUICK = {"quick_mixed": TrackingResultsSpec(seed=1, switch_rate=0.08, recall=0.75, false_tracks=3.0)}
SWEEP = {
    "perfect": TrackingResultsSpec(seed=2, track_recall=1.0, recall=1.0, switch_rate=0.0, swap_rate=0.0,
                                   false_tracks=0.0, center_sigma=0.0, classes_without_gt=False),
    "holes": TrackingResultsSpec(seed=3, recall=0.5, switch_rate=0.0),
    "switches": TrackingResultsSpec(seed=4, switch_rate=0.25, swap_rate=0.4),
    "score_ties": TrackingResultsSpec(seed=5, score_decimals=1),
    "int_ids": TrackingResultsSpec(seed=6, int_ids=True, score_decimals=2),
    "false_tracks": TrackingResultsSpec(seed=7, false_tracks=25.0, track_recall=0.6),
    "noisy": TrackingResultsSpec(seed=8, center_sigma=1.2),
    "few_tracks": TrackingResultsSpec(seed=9, track_recall=0.15, false_tracks=0.5),
}


def _gt_spec(quick: bool) -> NuScenesSpec:
    if quick:
        return NuScenesSpec(version="v1.0-trainval", scenes={"val": 2}, samples_per_scene=8,
                            annotations_per_sample=22, seed=11)
    return NuScenesSpec(version="v1.0-trainval", scenes={"val": 3}, samples_per_scene=10, annotations_per_sample=30,
                        seed=12, absent_categories=("vehicle.trailer",))  # a class without GT


def _pipeline_doc(gt) -> dict:
    """Detections -> fpeval's tracker -> the devkit's tracking format."""
    det = synthetic_results(gt, ResultsSpec(seed=21, nan_velocity=0.0, center_sigma=0.2, shuffle_samples=False))
    from fpeval.converters.nuscenes_results import read_results

    tmp = json.dumps(det)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "det.json"
        p.write_text(tmp)
        preds = read_results(p, gt)
    return tracking_document(track(preds, gt=gt), gt)


def _build(tmp, quick: bool) -> dict:
    oracle_python("nuscenes-tracking")  # skip early when the venv is absent
    root = tmp / "root"
    write_dataroot(root, _gt_spec(quick))
    gt = convert_tables(root, "v1.0-trainval", "val")
    docs = {name: synthetic_tracking_results(gt, spec) for name, spec in (QUICK if quick else SWEEP).items()}
    if not quick:
        docs["pipeline"] = _pipeline_doc(gt)
        docs["hungarian_pipeline"] = docs["pipeline"]  # the same file scored twice would be redundant: replaced below
        det_gt = gt
        from fpeval.converters.nuscenes_results import read_results

        p = tmp / "det.json"
        p.write_text(json.dumps(synthetic_results(det_gt, ResultsSpec(seed=22, nan_velocity=0.0))))
        docs["hungarian_pipeline"] = tracking_document(track(read_results(p, gt), gt=gt, hungarian=True, max_age=1), gt)
    cases = []
    for name, doc in docs.items():
        path = tmp / f"{name}.json"
        path.write_text(json.dumps(doc))
        cases.append({"name": name, "dataroot": str(root), "version": "v1.0-trainval", "eval_set": "val",
                      "result_path": str(path)})
    (tmp / "cases.json").write_text(json.dumps(cases))
    run_oracle("nuscenes-tracking", "nuscenes_tracking_runner.py", tmp / "cases.json", tmp / "oracle.json", timeout=3000)
    return {"gt": gt, "cases": {c["name"]: c for c in cases}, "oracle": json.loads((tmp / "oracle.json").read_text())}


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("trk_quick"), quick=True)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("trk_sweep"), quick=False)


def _same(a, b) -> bool:
    a = np.nan if a is None else a
    b = np.nan if b is None else b
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return abs(a - b) <= 1e-9


def _compare(parity, name) -> None:
    oracle = parity["oracle"][name]
    assert "error" not in oracle, oracle["error"]
    gt = parity["gt"]
    result = evaluate(gt, read_tracking_results(parity["cases"][name]["result_path"], gt))
    ours, theirs = result.summary(), oracle["summary"]
    bad = [f"{m}/{c}: {ours['label_metrics'][m][c]} vs {v}" for m, d in theirs["label_metrics"].items()
           for c, v in d.items() if not _same(ours["label_metrics"][m][c], v)]
    bad += [f"mean {m}: {ours[m]} vs {theirs[m]}" for m in theirs["label_metrics"] if not _same(ours[m], theirs[m])]
    details = result.details()
    for c, curves in oracle["details"].items():
        for k, values in curves.items():
            mine = details[c][k]
            if len(mine) != len(values) or not all(_same(x, y) for x, y in zip(mine, values, strict=True)):
                diffs = [(i, x, y) for i, (x, y) in enumerate(zip(mine, values, strict=False)) if not _same(x, y)]
                bad.append(f"curve {c}/{k}: {len(mine)} vs {len(values)} points, first differing (index, ours, devkit): {diffs[:3]}")
    assert not bad, "\n".join(bad[:20])
    assert ours["meta"] == theirs["meta"]
    # the case means something: tracks were matched
    assert np.nansum(list(ours["label_metrics"]["tp"].values())) > 0


def test_quick_parity(quick):
    _compare(quick, "quick_mixed")
    lm = quick["oracle"]["quick_mixed"]["summary"]["label_metrics"]
    assert sum(v for v in lm["ids"].values() if v == v) > 0  # ID switches happened and were counted


# "perfect" copies the GT boxes: distances ~0, where the devkit's per-threshold subsets round the
# BLAS product differently (metrics/nuscenes_tracking/algo.py, ClassFrames.run).
_SWEEP_PARAMS = [*SWEEP, "pipeline", "hungarian_pipeline"]


@pytest.mark.slow
@pytest.mark.parametrize("name", _SWEEP_PARAMS)
def test_parity_sweep(sweep, name):
    _compare(sweep, name)


@pytest.mark.slow
def test_sweep_exercises_every_rule(sweep):
    """The sweep holds interpolated boxes on both sides, fragmentations, ID switches, classes
    without GT and repeated thresholds."""
    gt = sweep["gt"]
    frag = ids = 0
    no_gt = set()
    interpolated = {"gt": 0, "pred": 0}
    repeated = False
    for name in sweep["cases"]:
        res = evaluate(gt, read_tracking_results(sweep["cases"][name]["result_path"], gt))
        frag += np.nansum(list(res.label_metrics["frag"].values()))
        ids += np.nansum(list(res.label_metrics["ids"].values()))
        no_gt |= {c for c, v in res.label_metrics["amota"].items() if v != v}
        interpolated["gt"] += res.counts["gt"]["interpolated"]
        interpolated["pred"] += res.counts["pred"]["interpolated"]
        for curves in res.curves.values():
            conf = curves["confidence"][~np.isnan(curves["confidence"])]
            repeated |= len(conf) != len(np.unique(conf))
    assert frag > 0 and ids > 0 and interpolated["gt"] > 0 and interpolated["pred"] > 0 and repeated
    assert no_gt, "no class without GT in the sweep"
