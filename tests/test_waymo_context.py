"""Frame context (``context.stats``) kept from Waymo v1 .tfrecord and v2 parquet ground truth,
through the .npz, and the frame subset helpers the breakdowns and ``--frames`` use."""

from __future__ import annotations

import numpy as np
import pytest

from fpeval import dataset
from fpeval.converters import waymo_tfrecord as wt
from tests.waymo_cases import box, gt_dataset


def test_tfrecord_keeps_context_stats(tmp_path):
    pytest.importorskip("google.protobuf")
    from tests.waymo_lidar_data import make_frame, write_segment

    rng = np.random.default_rng(0)
    frames = [make_frame(rng, "segA", i) for i in range(3)]
    frames[0].stats = ("Day", "location_sf", "sunny")
    frames[1].stats = ("Night", "location_phx", "rain")
    write_segment(tmp_path / "a.tfrecord", frames)
    ds = wt.read_tfrecords([tmp_path / "a.tfrecord"])
    assert ds.frames["time_of_day"].tolist() == ["Day", "Night", ""]
    assert ds.frames["location"].tolist() == ["location_sf", "location_phx", ""]
    assert ds.frames["weather"].tolist() == ["sunny", "rain", ""]
    dataset.save(ds, tmp_path / "gt.npz")
    back = dataset.load(tmp_path / "gt.npz")
    assert back.frames["time_of_day"].tolist() == ["Day", "Night", ""]


def test_v2_keeps_stats(tmp_path):
    pytest.importorskip("pyarrow")
    from fpeval.converters import waymo_parquet as wp
    from tests.waymo_v2_data import write_v2_folder

    e = write_v2_folder(tmp_path / "v2", seed=3, segments=2, frames=4, with_stats=True)
    ds = wp.read_v2(tmp_path / "v2")
    for name in ("time_of_day", "location", "weather"):
        assert ds.frames[name].tolist() == e[name].tolist()
    assert "" in ds.frames["time_of_day"].tolist()  # a frame without a stats row
    no_stats = wp.read_v2(_without_stats(tmp_path))
    assert "time_of_day" not in no_stats.frames or set(no_stats.frames["time_of_day"].tolist()) == {""}


def _without_stats(tmp_path):
    from tests.waymo_v2_data import write_v2_folder

    write_v2_folder(tmp_path / "plain", seed=3, segments=1, frames=2)
    return tmp_path / "plain"


def test_select_frames_keeps_boxes_of_the_kept_frames():
    gt = gt_dataset([[box(1), box(2)], [], [box(3)], [box(4), box(5), box(6)]])
    sub = gt.select_frames(np.array([True, False, False, True]))
    assert sub.frame_id.tolist() == [gt.frame_id[0], gt.frame_id[3]]
    assert sub.frame_offsets.tolist() == [0, 2, 5]
    assert sub.center[:, 0].tolist() == [1, 2, 4, 5, 6]
    dataset.validate(sub, "sub")
