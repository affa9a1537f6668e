"""Demo step: the NumPy FastPillars (tiny config, fixed-seed random weights) on a generated scene.

Random weights detect nothing useful: the step shows that the whole path runs (points ->
pillars -> MAPE -> backbone -> neck -> head -> decode -> NMS -> fpeval predictions .npz) and
scores the boxes against the scene's objects with a centre-distance match, which for random
weights is chance level.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fpeval.model.fusion import fused_key_shapes

DEMO_CONFIG = "tiny"
MATCH_DISTANCE = 2.0  # metres, BEV centre distance (the nuScenes 2 m threshold)


def seeded_weights(cfg, seed: int = 0) -> dict[str, np.ndarray]:
    """Fused weights drawn from a fixed seed: He-scaled convs, biases ~ N(0.2, 0.1)."""
    rng = np.random.default_rng(seed)
    out = {}
    for key, shape in fused_key_shapes(cfg).items():
        if len(shape) > 1:
            fan_in = shape[0] if key.startswith("neck.deblock_5") else int(np.prod(shape[1:]))
            out[key] = (rng.standard_normal(shape) * np.sqrt(1.0 / fan_in)).astype(np.float32)
        else:
            out[key] = rng.normal(0.2, 0.1, shape).astype(np.float32)
    return out


def demo_scene(cfg, seed: int = 0, n_objects: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A lidar-frame cloud: ground plus points on the surfaces of ``n_objects`` boxes.

    Returns points (N, C) float32, object centres (K, 3), object class ids (K,) (model labels).
    """
    rng = np.random.default_rng(seed)
    x0, y0, _, x1, y1, _ = cfg.input.pc_range
    n_cls = len(cfg.class_names)
    labels = rng.integers(0, n_cls, n_objects)
    centres = np.column_stack([rng.uniform(x0 + 1, x1 - 1, n_objects), rng.uniform(y0 + 1, y1 - 1, n_objects), np.full(n_objects, -0.9)])
    parts = [np.column_stack([rng.uniform(x0, x1, 20000), rng.uniform(y0, y1, 20000), rng.normal(-1.8, 0.05, 20000)])]
    for c in centres:
        size = rng.uniform([1.0, 0.6, 1.2], [4.5, 2.0, 1.8])
        parts.append(c + rng.uniform(-0.5, 0.5, (600, 3)) * size)
    xyz = np.concatenate(parts)
    cols = [xyz, rng.uniform(0, 255, (len(xyz), 1))]
    extra = cfg.input.num_point_features - 4
    if extra > 0:
        cols.append(np.zeros((len(xyz), extra)))
    return np.concatenate(cols, axis=1).astype(np.float32), centres, labels


def step_model(workdir: Path):
    """Run the tiny model on the demo scene; a :class:`fpeval.demo.section.DemoSection`."""
    from fpeval import dataset
    from fpeval.atomic import atomic_output
    from fpeval.demo.section import DemoSection, command_line
    from fpeval.model.backends.numpy import NumpyBackend
    from fpeval.model.config import load_config
    from fpeval.model.infer import infer_point_files
    from fpeval.model.weights_npz import export_fused

    cfg = load_config(DEMO_CONFIG)
    weights = workdir / "tiny_model.npz"
    export_fused(weights, seeded_weights(cfg), cfg)
    points, centres, labels = demo_scene(cfg)
    cloud = workdir / "demo_scene.npy"
    with atomic_output(cloud) as handle:
        np.save(handle, points)
    backend = NumpyBackend(cfg, seeded_weights(cfg))
    preds, results, stats = infer_point_files(backend, [cloud], source="fpeval demo (tiny, random weights)")
    out = workdir / "model_preds.npz"
    dataset.save(preds, out)
    rows = []
    for c, name in enumerate(cfg.class_names):
        sel = preds.label == c
        obj = labels == c
        d = np.hypot(preds.center[sel, None, 0] - centres[None, obj, 0], preds.center[sel, None, 1] - centres[None, obj, 1])
        found = int((d.min(axis=0) <= MATCH_DISTANCE).sum()) if sel.any() and obj.any() else 0
        scores = preds.score[sel]
        rows.append([name, int(obj.sum()), int(sel.sum()), f"{scores.mean():.3f}" if sel.any() else "-", f"{found}/{int(obj.sum())}"])
    t = results[0].times
    return DemoSection(
        name="model",
        title=f"NumPy FastPillars, config '{cfg.name}', fixed-seed RANDOM weights, one generated scene",
        columns=["class", "objects", "boxes", "mean score", f"objects with a box within {MATCH_DISTANCE:g} m"],
        rows=rows,
        notes=[
            "Random weights detect nothing useful: boxes and scores are arbitrary; this checks the path runs end to end.",
            f"{len(points)} points, {results[0].points_used} in the grid, forward {sum(v for k, v in t.items() if k != 'post'):.2f} s, post {t['post']:.3f} s.",
        ],
        files={"weights": str(weights), "points": str(cloud), "pred": str(out)},
        metrics={"boxes": int(preds.num_boxes), "frames": preds.num_frames, "dropped_points": stats.dropped_points},
        commands=[command_line("infer", "--numpy", "--weights", weights, "--points", cloud, "-o", out)],
    )
