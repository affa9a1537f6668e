"""Oracle runner (nuscenes-tracking venv, SciPy): linear_sum_assignment of each matrix.

Usage: python scipy_lsap_runner.py IN.npz OUT.npz  (arr_0, arr_1, ... -> (K, 2) row / column pairs)
"""

import sys

import numpy as np
from scipy.optimize import linear_sum_assignment

if __name__ == "__main__":
    z = np.load(sys.argv[1])
    out = [np.array(linear_sum_assignment(z[f"arr_{i}"])).T.reshape(-1, 2) for i in range(len(z.files))]
    np.savez(sys.argv[2], *out)
