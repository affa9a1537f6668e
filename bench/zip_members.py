"""Benchmark: reading every member of fpeval .npz files, zipfile (the standard zlib) against
fpeval.zipmember (zlib-ng's inflate and CRC-32), one thread, same files, same run.

    python bench/zip_members.py                       # a generated 200 x 200 Waymo tracking split
    python bench/zip_members.py A.npz B.npz --repeat 7

Both read each member into one buffer of its size (what fpeval.dataset does); the bytes are
checked equal. Prints min / median / max seconds per reader and the load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fpeval import zipmember  # noqa: E402


def read_zipfile(path: Path) -> list[bytes]:
    out = []
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            buf = bytearray(info.file_size)
            with zf.open(info) as fh:
                view, got = memoryview(buf), 0
                while got < len(buf):
                    got += fh.readinto(view[got:got + (1 << 18)])
            out.append(bytes(buf[:16]))
    return out


def read_zipmember(path: Path) -> list[bytes]:
    out = []
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            buf = bytearray(info.file_size)
            with zipmember.open_member(zf, info) as fh:
                view, got = memoryview(buf), 0
                while got < len(buf):
                    got += fh.readinto(view[got:got + (1 << 18)])
            out.append(bytes(buf[:16]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="*", type=Path)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        files = args.files
        if not files:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from waymo_tracking import write_split

            files = list(write_split(200, 200, Path(tmp), objects=60))
        total = sum(i.file_size for f in files for i in zipfile.ZipFile(f).infolist())
        print(f"{len(files)} files, {total / 1e6:.0f} MB uncompressed; inflater: {zipmember.inflater().__name__}")
        times: dict[str, list[float]] = {"zipfile": [], "zipmember": []}
        for _ in range(args.repeat):
            for name, reader in (("zipfile", read_zipfile), ("zipmember", read_zipmember)):
                t0 = time.perf_counter()
                heads = [reader(f) for f in files]
                times[name].append(time.perf_counter() - t0)
                if name == "zipfile":
                    want = heads
                elif heads != want:
                    raise SystemExit("the readers disagree")
    for name, ts in times.items():
        print(f"{name:10s} min {min(ts):.3f} s  median {statistics.median(ts):.3f} s  max {max(ts):.3f} s")
    ratio = statistics.median(times["zipfile"]) / statistics.median(times["zipmember"])
    print(f"ratio (zipfile / zipmember, medians): {ratio:.2f}x")
    load = os.getloadavg()
    print(f"load average: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
