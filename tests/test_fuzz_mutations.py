"""A seeded mutation fuzzer: byte flips, overwrites, insertions and truncations of small valid
files of every format, each run through the CLI in-process.

Any traceback, or an exit code other than 0 and 1, fails. Exit 0 must leave a valid fpeval file
(``dataset.load``); exit 1 must leave no output file and print one line naming the input.
"""

from __future__ import annotations

import random
import time
from pathlib import Path

import pytest

from fpeval import dataset
from tests.fuzz_inputs import run

CASES_PER_TARGET = 62
FEWER = {"points-npy": 20}  # each of these runs the model forward (~0.3 s): fewer cases
TIME_BUDGET_S = 60.0

# name -> (good file, suffix of the mutated copy, command line with {bad} / {out} / good names)
TARGETS = {
    "npz-pred": ("pred", ".npz", ["merge", "{bad}", "-o", "{out}"]),
    "npz-nus-gt": ("nus_gt", ".npz", ["merge", "{bad}", "-o", "{out}"]),
    "objects-bin": ("objects", ".bin", ["convert", "waymo", "{bad}", "-o", "{out}"]),
    "tfrecord": ("tfrecord", ".tfrecord", ["convert", "waymo", "{bad}", "--no-verify-crc", "-o", "{out}"]),
    "results-json": ("nus_results", ".json", ["convert", "nuscenes-results", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"]),
    "det3d-pkl": ("det3d_pkl", ".pkl", ["convert", "det3d", "{bad}", "--gt", "{nus_gt}", "-o", "{out}"]),
    "pcdet-pkl": ("pcdet_pkl", ".pkl", ["convert", "openpcdet", "{bad}", "--gt", "{gt}", "-o", "{out}"]),
    "points-npy": ("points_npy", ".npy", ["infer", "--numpy", "--weights", "{model}", "--points", "{bad}", "-o", "{out}"]),
    "checkpoint": ("checkpoint", ".pth", ["export-weights", "{bad}", "--config", "tiny", "-o", "{out}"]),
}


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One seeded mutation: flip bits, overwrite a byte, insert / delete bytes or truncate."""
    b = bytearray(data)
    op = rng.randrange(6)
    if op == 0 or not b:  # truncate
        return bytes(b[: rng.randrange(len(b) + 1)])
    if op == 1:  # flip 1-4 bits
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif op == 2:  # overwrite with an interesting byte
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.choice((0x00, 0xFF, 0x7F, 0x80, 0x0A, 0x22, 0x5B, 0x7D, 0x2E))
    elif op == 3:  # insert random bytes
        i = rng.randrange(len(b) + 1)
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    elif op == 4:  # delete a span
        i = rng.randrange(len(b))
        del b[i: i + rng.randint(1, 16)]
    else:  # duplicate a span
        i = rng.randrange(len(b))
        j = min(len(b), i + rng.randint(1, 64))
        b[j:j] = b[i:j]
    return bytes(b)


@pytest.fixture(scope="module")
def good(fuzz_good_inputs) -> dict[str, Path]:
    return fuzz_good_inputs  # built once per session (conftest.py)


@pytest.mark.slow  # full tier: docs/testing.md
def test_mutation_fuzzer(capsys, good, tmp_path):
    rng = random.Random(20240611)
    start = time.perf_counter()
    n = 0
    outcomes = {0: 0, 1: 0}
    for name, (src, suffix, argv) in TARGETS.items():
        data = good[src].read_bytes()
        for k in range(FEWER.get(name, CASES_PER_TARGET)):
            case_dir = tmp_path / f"{name}-{k}"
            case_dir.mkdir()
            bad = case_dir / f"bad{suffix}"
            bad.write_bytes(mutate(data, rng))
            out_dir = case_dir / "out"
            out_dir.mkdir()
            out = out_dir / "out.npz"
            names = {kk: str(v) for kk, v in good.items()} | {"bad": str(bad), "out": str(out)}
            code, stdout, err = run(capsys, *[w.format(**names) if "{" in w else w for w in argv])
            where = f"{name} case {k} ({bad}): exit {code}"
            assert code in (0, 1), f"{where}\n{err}"
            assert "Traceback" not in err, f"{where}\n{err}"
            if code == 0:
                dataset.load(out)  # a valid fpeval file
            else:
                lines = err.strip().splitlines()
                assert len(lines) == 1 and lines[0].startswith("fpeval: error: "), f"{where}\n{err}"
                assert not list(out_dir.iterdir()), f"{where}: output left behind"
            outcomes[code] += 1
            n += 1
    elapsed = time.perf_counter() - start
    assert n >= 500
    assert outcomes[1] > 0
    assert elapsed < TIME_BUDGET_S, f"{n} cases took {elapsed:.1f} s"
    print(f"mutation fuzzer: {n} cases in {elapsed:.1f} s, outcomes {outcomes}")
