from __future__ import annotations

import os

# Keep numba's cache out of the source tree and the test output deterministic.
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "fpeval-numba"))
