"""nuScenes JSON tables -> fpeval ground truth (``fpeval convert nuscenes``), without the devkit.

Reads ``<dataroot>/<version>/*.json`` directly and writes, for the samples of one split, what the
devkit's ``load_gt(nusc, split, DetectionBox)`` + ``add_center_dist`` + ``filter_eval_boxes``
would derive, precomputed (see the "nuScenes npz contract" in docs/nuscenes.md):

* frames: the split's samples in ``sample`` table order, with the LIDAR_TOP key frame's ego pose
  (translation verbatim), lidar calibration, key-frame path and the chain of up to 9 previous
  LIDAR_TOP sweeps (det3d's ``ref_from_car . car_from_global . global_from_car . car_from_lidar``);
* boxes: detection-class annotations in ``sample_annotation`` table order (the devkit's
  ``sample['anns']`` order), velocity exactly as ``NuScenes.box_velocity``, attribute, lidar and
  radar point counts, yaw as ``quaternion_yaw``, the bike-rack flag;
* racks: every ``static_object.bicycle_rack`` annotation of each sample.

Speed and memory: only the tables and fields needed are read; the large tables
(``sample_annotation``, ``sample_data``, ``ego_pose``) are parsed in blocks of records with the
stdlib JSON parser and only the records of the split (LIDAR_TOP records for ``sample_data``, the
poses referenced for ``ego_pose``) are kept, so no full table is ever held as Python objects.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from operator import itemgetter
from pathlib import Path

import numpy as np

from fpeval.dataset import Dataset, Meta, make_dataset, offsets_from_counts
from fpeval.errors import InputError

_HERE = Path(__file__).resolve().parent
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
BLOCK_BYTES = 1 << 24

ProgressFn = Callable[[int], None]


# ---- protocol data ------------------------------------------------------------------------
def detection_data() -> dict:
    """converters/nuscenes_detection.json: class / attribute names, category mapping, limits."""
    return json.loads((_HERE / "nuscenes_detection.json").read_text())


def predefined_splits() -> dict[str, list[str]]:
    """The devkit's ``create_splits_scenes()`` (converters/nuscenes_splits.json)."""
    return json.loads((_HERE / "nuscenes_splits.json").read_text())["splits"]


def split_scene_names(dataroot: str | Path, version: str, split: str) -> tuple[list[str], bool]:
    """Scene names of ``split`` and whether it is predefined.

    Predefined splits win over a custom ``<dataroot>/<version>/splits.json`` of the same name
    (devkit 1.2 ``is_predefined_split``) and get the devkit's version check; custom splits do not.
    """
    predefined = predefined_splits()
    if split in predefined:
        need = detection_data()["split_versions"][split]
        if not version.endswith(need):
            raise InputError(None, f"split '{split}' needs a *{need} version, got '{version}' (as the devkit's load_gt asserts)",
                             field="--split")
        return list(predefined[split]), True
    path = Path(dataroot) / version / "splits.json"
    if not path.exists():
        raise InputError(str(path), f"split '{split}' is not predefined ({', '.join(predefined)}) and there is no custom splits.json",
                         field="--split")
    doc = _load_json(path)
    if not isinstance(doc, dict) or split not in doc:
        raise InputError(str(path), f"custom split '{split}' not found", field=split)
    names = doc[split]
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise InputError(str(path), "must be a list of scene names", field=split)
    return names, False


# ---- JSON reading -------------------------------------------------------------------------
def _load_json(path: Path) -> object:
    try:
        with open(path, "rb") as fh:
            return json.loads(fh.read())
    except FileNotFoundError:
        raise InputError(str(path), "missing table file") from None
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise InputError(str(path), f"not UTF-8 text ({exc.reason})") from None


def _load_table(path: Path) -> list[dict]:
    doc = _load_json(path)
    if not isinstance(doc, list):
        raise InputError(str(path), "a nuScenes table must be a JSON list of records")
    for i, rec in enumerate(doc):
        if not isinstance(rec, dict):
            raise InputError(str(path), "record is not a JSON object", row=i)
    return doc


def iter_record_blocks(path: Path, block_bytes: int = BLOCK_BYTES,
                       on_bytes: ProgressFn | None = None) -> Iterator[list[dict]]:
    """Yield the records of a table (a JSON list of flat objects) in blocks, in file order.

    The file is read ``block_bytes`` at a time and cut after the last ``}`` of each block:
    nuScenes records hold no nested objects, so each cut ends a record unless a string value
    contains ``}``; then (and for any other surprise) the whole file is parsed at once, which
    also gives the exact JSON error.
    """
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise InputError(str(path), "missing table file") from None
    with fh:
        pending = b""
        first = True
        while True:
            data = fh.read(block_bytes)
            if on_bytes is not None and data:
                on_bytes(len(data))
            buf = pending + data
            if not data:
                break
            cut = buf.rfind(b"}")
            if cut < 0:
                pending = buf
                continue
            piece, pending = buf[: cut + 1], buf[cut + 1:]
            piece = piece.lstrip()
            if first:
                if not piece.startswith(b"["):
                    break  # not a list: the fallback reports it
                piece = piece[1:]
                first = False
            piece = piece.lstrip().lstrip(b",")
            try:
                records = json.loads(b"[" + piece + b"]")
            except (json.JSONDecodeError, UnicodeDecodeError):
                break
            if records and not all(type(r) is dict for r in records):
                break
            yield records
        else:  # pragma: no cover - the loop only ends by break
            pass
        tail = buf.strip() if not data else None
        if tail is not None and ((first and tail == b"[]") or (not first and tail == b"]")):
            return
    # Slow path: parse everything (exact error messages, odd formatting, '}' inside strings).
    records = _load_table(path)
    yield from (records[i: i + 100_000] for i in range(0, len(records), 100_000))


def _fields(path: Path, records: list[dict], names: tuple[str, ...], base_row: int) -> list[tuple]:
    """``[(rec[n] for n in names) for rec in records]`` with a one-line error naming the record."""
    get = itemgetter(*names)
    try:
        return list(map(get, records))
    except (KeyError, TypeError):
        for i, rec in enumerate(records):
            for name in names:
                if not isinstance(rec, dict) or name not in rec:
                    tok = rec.get("token", "?") if isinstance(rec, dict) else "?"
                    raise InputError(str(path), f"record (token {tok}) has no field '{name}'", row=base_row + i) from None
        raise


class _Table:
    """A small table read whole, with a token -> row index."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.records = _load_table(path)
        try:
            self.index = {rec["token"]: i for i, rec in enumerate(self.records)}
        except KeyError:
            row = next(i for i, r in enumerate(self.records) if "token" not in r)
            raise InputError(str(path), "record has no field 'token'", row=row) from None

    def get(self, token: str, field: str, who: str) -> dict:
        try:
            return self.records[self.index[token]]
        except (KeyError, TypeError):
            raise InputError(str(self.path), f"unknown token '{token}' referenced by {who}", field=field) from None

    def value(self, rec: dict, name: str, row: int | None = None) -> object:
        try:
            return rec[name]
        except KeyError:
            raise InputError(str(self.path), f"record (token {rec.get('token', '?')}) has no field '{name}'",
                             row=row if row is not None else self.index.get(rec.get("token"))) from None


# ---- geometry (pyquaternion / devkit formulas, vectorised) ---------------------------------
def normalised_quaternions(q: np.ndarray) -> np.ndarray:
    """(N, 4) [w, x, y, z] -> unit quaternions as pyquaternion's ``_normalise`` makes them.

    pyquaternion leaves q alone when ``|1 - q.q| < 1e-14`` and divides by ``sqrt(q.q)`` otherwise.
    """
    q = np.asarray(q, dtype=np.float64)
    ss = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3]
    unit = np.abs(1.0 - ss) < 1e-14
    norm = np.sqrt(ss)
    out = q.copy()
    scale = ~unit & (norm > 0)
    out[scale] = q[scale] / norm[scale, None]
    return out


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) [w, x, y, z] -> (N, 3, 3): pyquaternion ``rotation_matrix``.

    pyquaternion computes ``np.dot(Q, Qbar.conj().T)[1:, 1:]`` of the normalised quaternion's
    4x4 left / right product matrices; a batched ``np.matmul`` of the same matrices gives the
    same bits (verified against pyquaternion), a hand-written sum does not.
    """
    w, x, y, z = normalised_quaternions(q).T
    n = len(w)
    left = np.empty((n, 4, 4))
    right_t = np.empty((n, 4, 4))
    rows_left = ((w, -x, -y, -z), (x, w, -z, y), (y, z, w, -x), (z, -y, x, w))
    rows_right = ((w, -x, -y, -z), (x, w, z, -y), (y, -z, w, x), (z, y, -x, w))
    for i in range(4):
        for j in range(4):
            left[:, i, j] = rows_left[i][j]
            right_t[:, j, i] = rows_right[i][j]
    return np.matmul(left, right_t)[:, 1:, 1:]


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N,) devkit ``quaternion_yaw``: atan2 of the rotated x axis, ``R . [1, 0, 0]``."""
    v = np.matmul(rotation_matrices(q), np.array([1.0, 0.0, 0.0]))
    return np.arctan2(v[:, 1], v[:, 0])


def transform_matrices(translation: np.ndarray, rotation: np.ndarray, inverse: bool = False) -> np.ndarray:
    """(N, 3), (N, 4) -> (N, 4, 4): devkit ``transform_matrix`` (inverse = R^T, -R^T t)."""
    r = rotation_matrices(rotation)
    t = np.asarray(translation, dtype=np.float64)
    tm = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
    if inverse:
        rt = np.transpose(r, (0, 2, 1))
        tm[:, :3, :3] = rt
        tm[:, :3, 3] = np.matmul(rt, -t[:, :, None])[:, :, 0]
    else:
        tm[:, :3, :3] = r
        tm[:, :3, 3] = t
    return tm


def centres_in_boxes(points: np.ndarray, centre: np.ndarray, wlh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(P, 3) points x (R,) boxes -> (P, R) bool: devkit ``points_in_box`` (corner based, inclusive).

    ``wlh`` is the devkit's (w, l, h) order, ``rotation`` quaternions [w, x, y, z].
    """
    r = rotation_matrices(rotation)  # (R, 3, 3)
    w, length, h = wlh[:, 0], wlh[:, 1], wlh[:, 2]
    # corners 0, 4, 1, 3 of Box.corners(): (l/2, w/2, h/2), (-l/2, w/2, h/2), (l/2, -w/2, h/2), (l/2, w/2, -h/2)
    local = np.stack([np.stack([length / 2, w / 2, h / 2], 1), np.stack([-length / 2, w / 2, h / 2], 1),
                      np.stack([length / 2, -w / 2, h / 2], 1), np.stack([length / 2, w / 2, -h / 2], 1)], 1)
    corners = np.einsum("rij,rkj->rki", r, local) + centre[:, None, :]  # (R, 4, 3)
    p1 = corners[:, 0]
    axes = corners[:, 1:] - p1[:, None, :]  # i, j, k: (R, 3, 3)
    v = points[:, None, :] - p1[None, :, :]  # (P, R, 3)
    proj = np.einsum("rak,prk->pra", axes, v)
    lim = np.einsum("rak,rak->ra", axes, axes)
    return ((proj >= 0) & (proj <= lim[None])).all(axis=2)


# ---- the converter ------------------------------------------------------------------------
def _numbers(path: Path, values: list, width: int, field: str, tokens: list[str], base: int = 0) -> np.ndarray:
    """list of length-``width`` number lists -> (N, width) float64, or an error naming the record."""
    try:
        arr = np.array(values, dtype=np.float64)
        if arr.shape == (len(values), width):
            bad = np.isnan(arr).any(axis=1)
            if not bad.any():
                return arr
            i = int(np.flatnonzero(bad)[0])
            raise InputError(str(path), f"record (token {tokens[i]}) has NaN or null in '{field}'", field=field)
    except (TypeError, ValueError):
        pass
    for i, row in enumerate(values):
        ok = isinstance(row, list) and len(row) == width and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and v == v for v in row)
        if not ok:
            raise InputError(str(path), f"record (token {tokens[i]}) needs {width} numbers in '{field}', got {json.dumps(row)[:80]}",
                             field=field)
    raise InputError(str(path), "could not read numbers", field=field)


def _ints(path: Path, values: list, field: str, tokens: list[str]) -> np.ndarray:
    for i, v in enumerate(values):
        if not isinstance(v, int) or isinstance(v, bool):
            raise InputError(str(path), f"record (token {tokens[i]}) needs an integer '{field}', got {json.dumps(v)[:40]}", field=field)
    return np.array(values, dtype=np.int64)


def convert_tables(dataroot: str | Path, version: str = "v1.0-trainval", split: str = "val",
                   progress: ProgressFn | None = None, block_bytes: int = BLOCK_BYTES) -> Dataset:
    """Read the nuScenes tables of ``dataroot``/``version`` and return the GT of ``split``.

    ``progress(n)`` is called with the number of bytes read from the large tables.
    Raises :class:`~fpeval.errors.InputError` for a missing table, bad JSON, unknown tokens,
    a split / version mismatch and an annotation with more than one attribute.
    """
    det = detection_data()
    root = Path(dataroot)
    table_dir = root / version
    if not table_dir.is_dir():
        raise InputError(str(table_dir), f"no tables for version '{version}' (folder missing)")
    for name in TABLES:
        if not (table_dir / f"{name}.json").exists():
            raise InputError(str(table_dir / f"{name}.json"), "missing table file")
    scenes_wanted, predefined = split_scene_names(root, version, split)
    advance = progress or (lambda n: None)

    # Small tables.
    category = _Table(table_dir / "category.json")
    attribute = _Table(table_dir / "attribute.json")
    instance = _Table(table_dir / "instance.json")
    sensor = _Table(table_dir / "sensor.json")
    calib = _Table(table_dir / "calibrated_sensor.json")
    scene = _Table(table_dir / "scene.json")
    sample = _Table(table_dir / "sample.json")

    class_index = {name: i for i, name in enumerate(det["class_names"])}
    attr_index = {name: i for i, name in enumerate(det["attribute_names"])}
    cat_label: dict[str, int] = {}  # category token -> label, -1 ignored, -2 bike rack
    for rec in category.records:
        name = category.value(rec, "name")
        mapped = det["category_to_detection_name"].get(name)
        cat_label[rec["token"]] = class_index[mapped] if mapped is not None else (-2 if name == det["bike_rack_category"] else -1)
    inst_label: dict[str, int] = {}
    for row, rec in enumerate(instance.records):
        ctok = instance.value(rec, "category_token", row)
        if ctok not in cat_label:
            raise InputError(str(instance.path), f"instance {rec['token']} has unknown category_token '{ctok}'", row=row)
        inst_label[rec["token"]] = cat_label[ctok]
    attr_of_token: dict[str, int] = {}
    for rec in attribute.records:
        name = attribute.value(rec, "name")
        attr_of_token[rec["token"]] = attr_index.get(name, -99)

    # Samples of the split, in sample table order.
    wanted = set(scenes_wanted)
    scene_name_of: dict[str, str] = {}
    for row, rec in enumerate(scene.records):
        scene_name_of[rec["token"]] = str(scene.value(rec, "name", row))
    if not sample.records:
        raise InputError(str(sample.path), "the database has no samples (the devkit asserts this)")
    sample_ts: dict[str, int] = {}
    frame_of: dict[str, int] = {}
    frame_tokens: list[str] = []
    frame_scene: list[str] = []
    frame_ts: list[int] = []
    for row, rec in enumerate(sample.records):
        ts = sample.value(rec, "timestamp", row)
        if not isinstance(ts, int) or isinstance(ts, bool):
            raise InputError(str(sample.path), f"sample {rec['token']} needs an integer timestamp", field="timestamp", row=row)
        sample_ts[rec["token"]] = ts
        stok = sample.value(rec, "scene_token", row)
        if stok not in scene_name_of:
            raise InputError(str(sample.path), f"sample {rec['token']} has unknown scene_token '{stok}'", row=row)
        name = scene_name_of[stok]
        if name in wanted:
            frame_of[rec["token"]] = len(frame_tokens)
            frame_tokens.append(rec["token"])
            frame_scene.append(name)
            frame_ts.append(ts)
    n_frames = len(frame_tokens)

    # sample_annotation: keep the split's records, in table order.
    ann_path = table_dir / "sample_annotation.json"
    ann_fields = ("token", "sample_token", "instance_token", "attribute_tokens", "translation", "size", "rotation",
                  "prev", "next", "num_lidar_pts", "num_radar_pts")
    cols: list[list] = [[] for _ in ann_fields]
    total_anns = 0
    row0 = 0
    for block in iter_record_blocks(ann_path, block_bytes, advance):
        rows = _fields(ann_path, block, ann_fields, row0)
        row0 += len(block)
        total_anns += len(block)
        for r in rows:
            if r[1] not in frame_of and r[1] not in sample_ts:
                raise InputError(str(ann_path), f"annotation {r[0]} has unknown sample_token '{r[1]}'", field="sample_token")
        kept = [r for r in rows if r[1] in frame_of]
        if kept:
            for c, values in zip(cols, zip(*kept, strict=True), strict=True):
                c.extend(values)
    if split == "test" and total_anns == 0:
        raise InputError(str(ann_path), "split 'test' has no annotations (the devkit refuses to evaluate it)")
    (a_tok, a_sample, a_inst, a_attr, a_trans, a_size, a_rot, a_prev, a_next, a_lidar, a_radar) = cols
    n_ann = len(a_tok)
    translation = _numbers(ann_path, a_trans, 3, "translation", a_tok) if n_ann else np.zeros((0, 3))
    size_wlh = _numbers(ann_path, a_size, 3, "size", a_tok) if n_ann else np.zeros((0, 3))
    rotation = _numbers(ann_path, a_rot, 4, "rotation", a_tok) if n_ann else np.zeros((0, 4))
    num_lidar = _ints(ann_path, a_lidar, "num_lidar_pts", a_tok)
    num_radar = _ints(ann_path, a_radar, "num_radar_pts", a_tok)
    ann_frame = np.fromiter((frame_of[s] for s in a_sample), dtype=np.int64, count=n_ann)
    label = np.empty(n_ann, dtype=np.int64)
    for i, itok in enumerate(a_inst):
        lab = inst_label.get(itok)
        if lab is None:
            raise InputError(str(ann_path), f"annotation {a_tok[i]} has unknown instance_token '{itok}'", field="instance_token")
        label[i] = lab
    is_box = label >= 0
    attribute_col = np.full(n_ann, -1, dtype=np.int64)
    for i in np.flatnonzero(is_box).tolist():
        toks = a_attr[i]
        if not isinstance(toks, list):
            raise InputError(str(ann_path), f"annotation {a_tok[i]}: attribute_tokens must be a list", field="attribute_tokens")
        if len(toks) == 1:
            a = attr_of_token.get(toks[0])
            if a is None:
                raise InputError(str(ann_path), f"annotation {a_tok[i]} has unknown attribute token '{toks[0]}'", field="attribute_tokens")
            if a == -99:
                raise InputError(str(attribute.path), f"attribute '{attribute.get(toks[0], 'token', a_tok[i])['name']}' of annotation {a_tok[i]} is not a detection attribute",
                                 field="name")
            attribute_col[i] = a
        elif len(toks) > 1:
            raise InputError(str(ann_path), f"annotation {a_tok[i]} has {len(toks)} attributes; GT annotations must not have more than one (devkit load_gt)",
                             field="attribute_tokens")

    # Velocity exactly as NuScenes.box_velocity: centred difference over prev / next.
    velocity = _box_velocity(ann_path, is_box, a_tok, a_prev, a_next, a_sample, translation, sample_ts, block_bytes)

    # Racks per sample and the in-rack flags of bicycles / motorcycles.
    is_rack = label == -2
    rack_rows = np.flatnonzero(is_rack)
    rack_frame = ann_frame[rack_rows]
    rack_order = np.argsort(rack_frame, kind="stable")
    rack_rows, rack_frame = rack_rows[rack_order], rack_frame[rack_order]
    cycle_labels = [class_index[c] for c in det["bike_rack_filtered_classes"]]
    in_rack = np.zeros(n_ann, dtype=bool)
    if len(rack_rows):
        cyc = np.flatnonzero(is_box & np.isin(label, cycle_labels))
        rack_start = offsets_from_counts(np.bincount(rack_frame, minlength=n_frames))
        for f in np.unique(ann_frame[cyc]).tolist():
            rs = rack_rows[rack_start[f]: rack_start[f + 1]]
            if not len(rs):
                continue
            bikes = cyc[ann_frame[cyc] == f]
            inside = centres_in_boxes(translation[bikes], translation[rs], size_wlh[rs], rotation[rs])
            in_rack[bikes] = inside.any(axis=1)

    # LIDAR_TOP sample_data: key frames and the sweep chains.
    lidar_channel = det["lidar_channel"]
    lidar_sensor = {rec["token"] for rec in sensor.records if sensor.value(rec, "channel") == lidar_channel}
    lidar_calib = {}
    for row, rec in enumerate(calib.records):
        if calib.value(rec, "sensor_token", row) in lidar_sensor:
            lidar_calib[rec["token"]] = row
    sd_path = table_dir / "sample_data.json"
    sd_fields = ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "is_key_frame",
                 "filename", "prev")
    sd: dict[str, tuple] = {}
    key_frame: dict[str, str] = {}
    calib_tokens = set(calib.index)
    row0 = 0
    for block in iter_record_blocks(sd_path, block_bytes, advance):
        rows = _fields(sd_path, block, sd_fields, row0)
        row0 += len(block)
        for r in rows:
            if r[3] in lidar_calib:
                sd[r[0]] = r
                if r[5] and r[1] in frame_of:
                    key_frame[r[1]] = r[0]  # last key frame wins, as in the devkit's reverse index
            elif r[3] not in calib_tokens:
                raise InputError(str(sd_path), f"sample_data {r[0]} has unknown calibrated_sensor_token '{r[3]}'",
                                 field="calibrated_sensor_token")
    max_sweeps = int(det["max_sweeps"])
    key_tokens: list[str] = []
    sweep_tokens: list[list[str]] = []
    for tok in frame_tokens:
        k = key_frame.get(tok)
        if k is None:
            raise InputError(str(sd_path), f"sample {tok} has no {lidar_channel} key frame", field="sample_token")
        key_tokens.append(k)
        chain: list[str] = []
        cur = sd[k]
        while len(chain) < max_sweeps and cur[7] != "":
            prev = sd.get(cur[7])
            if prev is None:
                raise InputError(str(sd_path), f"sample_data {cur[0]} has prev '{cur[7]}' that is not a {lidar_channel} sample_data",
                                 field="prev")
            chain.append(prev[0])
            cur = prev
        sweep_tokens.append(chain)

    # ego_pose: only the poses referenced.
    needed = {sd[t][2] for t in key_tokens}
    needed.update(sd[t][2] for chain in sweep_tokens for t in chain)
    pose_path = table_dir / "ego_pose.json"
    poses: dict[str, tuple] = {}
    row0 = 0
    for block in iter_record_blocks(pose_path, block_bytes, advance):
        for rec in block:
            tok = rec.get("token")
            if tok in needed:
                try:
                    poses[tok] = (rec["translation"], rec["rotation"])
                except KeyError as exc:
                    raise InputError(str(pose_path), f"record (token {tok}) has no field '{exc.args[0]}'") from None
        row0 += len(block)
    missing = needed - poses.keys()
    if missing:
        tok = min(missing)
        who = next(t for t, r in sd.items() if r[2] == tok)
        raise InputError(str(sd_path), f"sample_data {who} has unknown ego_pose_token '{tok}'", field="ego_pose_token")

    def pose_arrays(sd_tokens: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        ptoks = [sd[t][2] for t in sd_tokens]
        pt = _numbers(pose_path, [poses[p][0] for p in ptoks], 3, "translation", ptoks) if ptoks else np.zeros((0, 3))
        pr = _numbers(pose_path, [poses[p][1] for p in ptoks], 4, "rotation", ptoks) if ptoks else np.zeros((0, 4))
        ctoks = [sd[t][3] for t in sd_tokens]
        crec = [calib.records[lidar_calib[c]] for c in ctoks]
        ct = _numbers(calib.path, [calib.value(r, "translation") for r in crec], 3, "translation", ctoks) if ctoks else np.zeros((0, 3))
        cr = _numbers(calib.path, [calib.value(r, "rotation") for r in crec], 4, "rotation", ctoks) if ctoks else np.zeros((0, 4))
        return pt, pr, ct, cr

    kpt, kpr, kct, kcr = pose_arrays(key_tokens)
    global_from_car = transform_matrices(kpt, kpr)
    car_from_lidar = transform_matrices(kct, kcr)
    counts = [len(c) for c in sweep_tokens]
    flat_sweeps = [t for c in sweep_tokens for t in c]
    spt, spr, sct, scr = pose_arrays(flat_sweeps)
    sweep_frame = np.repeat(np.arange(n_frames), counts)
    ref_from_car = transform_matrices(kct, kcr, inverse=True)[sweep_frame]
    car_from_global = transform_matrices(kpt, kpr, inverse=True)[sweep_frame]
    # det3d: reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current])
    sweep_to_lidar = ((ref_from_car @ car_from_global) @ transform_matrices(spt, spr)) @ transform_matrices(sct, scr)
    key_ts = np.array([sd[t][4] for t in key_tokens], dtype=np.int64)
    sweep_ts = np.array([sd[t][4] for t in flat_sweeps], dtype=np.int64)
    sweep_lag = 1e-6 * key_ts[sweep_frame].astype(np.float64) - 1e-6 * sweep_ts.astype(np.float64) \
        if len(flat_sweeps) else np.zeros(0)

    # Assemble.
    boxes = np.flatnonzero(is_box)
    wlh = size_wlh[boxes]
    meta = Meta(kind="gt", dataset="nuscenes", box_frame="global", class_names=tuple(det["class_names"]),
                attribute_names=tuple(det["attribute_names"]), source=str(root),
                extra={"version": version, "split": split, "predefined_split": predefined,
                       "samples": n_frames, "annotations_read": total_anns})
    return make_dataset(
        meta,
        frames={"frame_id": np.array(frame_tokens, dtype=str), "timestamp_us": np.array(frame_ts, dtype=np.int64),
                "scene_name": np.array(frame_scene, dtype=str), "ego_pose": global_from_car,
                "lidar_to_ego": car_from_lidar, "lidar_path": np.array([sd[t][6] for t in key_tokens], dtype=str)},
        boxes={"center": translation[boxes], "size": wlh[:, [1, 0, 2]], "yaw": quaternion_yaw(rotation[boxes]),
               "rotation": rotation[boxes], "velocity": velocity[boxes], "label": label[boxes],
               "attribute": attribute_col[boxes], "num_points": num_lidar[boxes], "num_radar_points": num_radar[boxes],
               "track_id": np.array([a_inst[i] for i in boxes.tolist()], dtype=str) if len(boxes) else np.zeros(0, dtype="<U1"),
               "in_bike_rack": in_rack[boxes], "score": np.full(len(boxes), np.nan)},
        box_frame=ann_frame[boxes],
        sweeps={"sweep_path": np.array([sd[t][6] for t in flat_sweeps], dtype=str) if flat_sweeps else np.zeros(0, dtype="<U1"),
                "sweep_to_lidar": sweep_to_lidar.reshape(-1, 4, 4), "sweep_time_lag": sweep_lag},
        sweep_offsets=offsets_from_counts(counts),
        racks={"rack_center": translation[rack_rows], "rack_size": size_wlh[rack_rows][:, [1, 0, 2]],
               "rack_rotation": rotation[rack_rows]},
        rack_offsets=offsets_from_counts(np.bincount(rack_frame, minlength=n_frames)[:n_frames]),
    )


def _box_velocity(path: Path, is_box: np.ndarray, tokens: list[str], prev: list[str], nxt: list[str],
                  sample_of: list[str], translation: np.ndarray, sample_ts: dict[str, int],
                  block_bytes: int) -> np.ndarray:
    """(N, 2) velocity xy of every annotation row (NaN where the devkit returns NaN).

    ``box_velocity``: first = prev or current, last = next or current; NaN without both;
    ``time_diff = 1e-6 * ts(last) - 1e-6 * ts(first)`` (each scaled separately, as the devkit);
    NaN if it exceeds 1.5 s (3 s with both neighbours), else ``(pos_last - pos_first) / time_diff``.
    Neighbours outside the split are looked up in a second pass over the table.
    """
    n = len(tokens)
    row_of = {t: i for i, t in enumerate(tokens)}
    outside: dict[str, tuple] = {}
    need = {t for i in np.flatnonzero(is_box).tolist() for t in (prev[i], nxt[i]) if t != "" and t not in row_of}
    if need:
        for block in iter_record_blocks(path, block_bytes):
            for rec in block:
                if rec.get("token") in need:
                    outside[rec["token"]] = (rec.get("translation"), rec.get("sample_token"))
        missing = need - outside.keys()
        if missing:
            tok = min(missing)
            who = next(tokens[i] for i in range(n) if prev[i] == tok or nxt[i] == tok)
            raise InputError(str(path), f"annotation {who} refers to unknown annotation '{tok}' (prev / next)", field="prev")
    vel = np.full((n, 2), np.nan)

    def pos_time(tok: str, i_self: int) -> tuple[np.ndarray, float]:
        if tok == "":
            return translation[i_self], 1e-6 * sample_ts[sample_of[i_self]]
        j = row_of.get(tok)
        if j is not None:
            return translation[j], 1e-6 * sample_ts[sample_of[j]]
        t, s = outside[tok]
        if s not in sample_ts:
            raise InputError(str(path), f"annotation {tok} has unknown sample_token '{s}'", field="sample_token")
        return np.array(t, dtype=np.float64), 1e-6 * sample_ts[s]

    for i in np.flatnonzero(is_box).tolist():
        has_prev, has_next = prev[i] != "", nxt[i] != ""
        if not has_prev and not has_next:
            continue
        p_first, t_first = pos_time(prev[i], i)
        p_last, t_last = pos_time(nxt[i], i)
        time_diff = t_last - t_first
        max_time_diff = 3.0 if (has_prev and has_next) else 1.5
        if time_diff > max_time_diff:
            continue
        diff = p_last - p_first
        with np.errstate(divide="ignore", invalid="ignore"):
            vel[i] = (diff / time_diff)[:2]
    return vel


def default_output_name(split: str) -> str:
    return f"nuscenes_{split}_gt.npz"


def table_bytes(dataroot: str | Path, version: str) -> int:
    """Bytes of the three large tables (the unit of the progress callback)."""
    d = Path(dataroot) / version
    return sum(os.path.getsize(d / f"{t}.json") for t in ("sample_annotation", "sample_data", "ego_pose")
               if (d / f"{t}.json").exists())
