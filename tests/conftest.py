from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def fuzz_good_inputs(tmp_path_factory):
    """The fuzzers' good inputs of every format (tests/fuzz_inputs.build_inputs), built once per
    session: the corpus and the mutation fuzzer read the same files and never write them."""
    from tests.fuzz_inputs import build_inputs

    return build_inputs(tmp_path_factory.mktemp("fuzz-good"))
