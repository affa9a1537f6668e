from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def fuzz_good_inputs(tmp_path_factory):
    """The fuzzers' good inputs of every format (tests/fuzz_inputs.build_inputs), built once per
    session: the corpus and the mutation fuzzer read the same files and never write them."""
    from tests.fuzz_inputs import build_inputs

    return build_inputs(tmp_path_factory.mktemp("fuzz-good"))


def full_tier(request) -> bool:
    """True when the session runs ``slow`` tests too (``bash scripts/test.sh --full``, plain
    ``pytest``): a parity fixture then sends its whole sweep to the oracle; in the default tier
    (``-m "not slow"``) only its quick cases, checked by the same assertions (docs/testing.md)."""
    return any(item.get_closest_marker("slow") for item in request.session.items)
