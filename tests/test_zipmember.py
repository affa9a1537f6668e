"""fpeval.zipmember against zipfile: the same bytes, the same refusals of damaged members."""

from __future__ import annotations

import zipfile
import zlib

import numpy as np
import pytest

from fpeval import zipmember


def _archive(path, members, method=zipfile.ZIP_DEFLATED, **kw):
    with zipfile.ZipFile(path, "w", compression=method, **kw) as zf:
        for name, data in members.items():
            with zf.open(name, "w", force_zip64=True) as fh:
                fh.write(data)
    return path


def _members():
    rng = np.random.default_rng(0)
    return {"empty": b"", "one": b"x", "text": b"abc" * 100_000,
            "noise": rng.integers(0, 256, 3_000_000, dtype=np.uint8).tobytes(),
            "floats": np.cumsum(rng.normal(size=400_000)).astype(np.float32).tobytes()}


def _read_all(stream, sizes=(7, 1000, 1 << 16)):
    out, k = bytearray(), 0
    while True:
        piece = stream.read(sizes[k % len(sizes)])
        k += 1
        if not piece:
            return bytes(out)
        out += piece


@pytest.mark.parametrize("method", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED])
@pytest.mark.parametrize("module", ["zlib", "zlib_ng"])
def test_members_read_as_zipfile_reads_them(tmp_path, monkeypatch, method, module):
    if module == "zlib":
        monkeypatch.setattr(zipmember, "inflater", lambda: zlib)
    members = _members()
    path = _archive(tmp_path / "a.zip", members, method)
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            with zipmember.open_member(zf, info) as stream:
                assert isinstance(stream, zipmember.MemberStream)
                got = _read_all(stream)
                assert stream.tell() == info.file_size
            assert got == members[info.filename] == zf.read(info)
            with zipmember.open_member(zf, info) as stream:  # readinto the whole buffer at once
                buf = bytearray(info.file_size + 10)
                assert stream.readinto(buf) == info.file_size and bytes(buf[:info.file_size]) == got


def test_np_savez_compressed_files_and_other_methods(tmp_path):
    arrays = {"a": np.arange(10_000.0), "b": np.array(["x", "yz"])}
    np.savez_compressed(tmp_path / "c.npz", **arrays)
    with zipfile.ZipFile(tmp_path / "c.npz") as zf:
        for info in zf.infolist():
            with zipmember.open_member(zf, info) as stream:
                assert _read_all(stream) == zf.read(info)
    path = _archive(tmp_path / "b.zip", {"x": b"hello" * 1000}, zipfile.ZIP_BZIP2)
    with zipfile.ZipFile(path) as zf:
        with zipmember.open_member(zf, zf.getinfo("x")) as stream:  # not ours: zipfile's own reader
            assert not isinstance(stream, zipmember.MemberStream)
            assert stream.read() == b"hello" * 1000


def _damage(path, offset_in_member, name):
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(name)
    data = bytearray(path.read_bytes())
    head = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    data[head + offset_in_member] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("method", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED])
def test_damaged_members_are_refused_like_zipfile_refuses_them(tmp_path, method):
    path = _archive(tmp_path / "a.zip", {"text": b"abcdefgh" * 50_000}, method)
    _damage(path, 20_000 if method == zipfile.ZIP_STORED else 40, "text")
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("text")
        with pytest.raises((zipfile.BadZipFile, zlib.error)):
            zf.read(info)
        with pytest.raises((zipfile.BadZipFile, ValueError)), zipmember.open_member(zf, info) as stream:
            _read_all(stream)


def test_a_bad_local_header_and_a_truncated_archive(tmp_path):
    path = _archive(tmp_path / "a.zip", {"text": _members()["noise"]})
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("text")
    data = bytearray(path.read_bytes())
    data[info.header_offset] = ord("Q")
    (tmp_path / "h.zip").write_bytes(bytes(data))
    with zipfile.ZipFile(tmp_path / "h.zip") as zf, pytest.raises(zipfile.BadZipFile, match="local file header"):
        zipmember.open_member(zf, zf.getinfo("text"))
    with zipfile.ZipFile(path) as zf:
        stream = zipmember.open_member(zf, zf.getinfo("text"))
    path.write_bytes(path.read_bytes()[: info.header_offset + 100_000])  # the data ends early
    with stream:  # reads short, as a file does; fpeval.dataset then names the missing bytes
        assert 0 < len(_read_all(stream)) < info.file_size


def test_a_member_that_inflates_far_reads_in_linear_time(tmp_path):
    # zeros deflate ~1000:1: inflating with an output limit made zlib copy the unread input at
    # every call (quadratic; the mutation fuzzer waited minutes on such a member)
    path = _archive(tmp_path / "z.zip", {"zeros": bytes(300_000_000)})
    import time

    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("zeros")
        t0 = time.perf_counter()
        with zipmember.open_member(zf, info) as stream:
            total = 0
            while piece := stream.read(4096):  # small reads, as a header parser makes
                total += len(piece)
        assert total == info.file_size
    assert time.perf_counter() - t0 < 20
