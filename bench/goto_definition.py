"""Where an editor's go-to-definition lands for ``fpeval.metrics.nuscenes.evaluate`` (jedi).

The repository keeps ``converters/`` and ``metrics/`` at the top; they are served as
``fpeval.converters`` / ``fpeval.metrics``. Python can be taught that at run time (a meta-path
finder), static tools cannot: this script asks jedi (the engine behind most editors' Python
go-to-definition) from a file in the checkout and from a file elsewhere, with the project's
environment. docs/architecture.md ("Installed names") has the table it printed.

Run with any Python that has jedi (it is not an fpeval dependency)::

    python bench/goto_definition.py --python .venv/bin/python
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import jedi

ROOT = Path(__file__).resolve().parents[1]
PROBE = ("from fpeval.metrics.nuscenes import evaluate\n"
         "from fpeval.converters import nuscenes_results\n"
         "evaluate\n"
         "nuscenes_results\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--python", default=str(ROOT / ".venv" / "bin" / "python"), help="the project's interpreter")
    args = parser.parse_args()
    env = jedi.create_environment(args.python, safe=False)
    links = {name: os.path.islink(ROOT / "fpeval" / name) for name in ("converters", "metrics")}
    print(f"jedi {jedi.__version__}; fpeval/converters, fpeval/metrics symlinks: {links}; {args.python}")
    with tempfile.TemporaryDirectory() as elsewhere:
        for where, project in (("in the checkout", ROOT), ("elsewhere", Path(elsewhere))):
            script = jedi.Script(PROBE, path=str(project / "probe.py"), environment=env, project=jedi.Project(project))
            for line, name in ((3, "fpeval.metrics.nuscenes.evaluate"), (4, "fpeval.converters.nuscenes_results")):
                found = script.goto(line, 1, follow_imports=True)
                target = f"{found[0].module_path}:{found[0].line}" if found else "NOT FOUND"
                print(f"{where:16} {name:36} -> {target}")


if __name__ == "__main__":
    main()
