"""Write converters/nuscenes_splits.json from the devkit's ``create_splits_scenes()``.

Run once with the nuScenes oracle Python (the devkit is never imported by fpeval itself):

    ~/.cache/fpeval-oracles/nuscenes/bin/python scripts/extract_nuscenes_splits.py

The output maps split name -> list of scene names, in the devkit's order, plus the devkit
version it came from.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import nuscenes
from nuscenes.utils.splits import create_splits_scenes  # oracle venv only

OUT = Path(__file__).resolve().parents[1] / "converters" / "nuscenes_splits.json"


def main() -> None:
    splits = create_splits_scenes()
    version = getattr(nuscenes, "__version__", None)
    if version is None:
        from importlib.metadata import version as pkg_version

        version = pkg_version("nuscenes-devkit")
    doc = {"source": f"nuscenes-devkit {version} nuscenes/utils/splits.py create_splits_scenes()",
           "splits": {name: list(scenes) for name, scenes in splits.items()}}
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    sys.stdout.write(f"wrote {OUT}: " + ", ".join(f"{k} {len(v)}" for k, v in splits.items()) + "\n")


if __name__ == "__main__":
    main()
