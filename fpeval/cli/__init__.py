"""The ``fpeval`` command line: one thin function per verb, grouped by module.

Each command parses its arguments, calls library functions and prints. Library errors of type
:class:`fpeval.errors.FpevalError` become one line on stderr and exit code 1.
"""

from __future__ import annotations

import typer

from fpeval.errors import FpevalError

app = typer.Typer(
    name="fpeval",
    help=(
        "FastPillars evaluation and dataset conversion: official Waymo and nuScenes metrics "
        "without TensorFlow or the devkits, and a NumPy reference forward of the model.\n\n"
        "Results and --json documents go to stdout; tables and progress go to stderr."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
convert_app = typer.Typer(
    help="Convert official annotations or predictions into an fpeval .npz.", no_args_is_help=True
)
export_app = typer.Typer(
    help="Write an fpeval .npz back out in an official submission format.", no_args_is_help=True
)
app.add_typer(convert_app, name="convert")
app.add_typer(export_app, name="export")

# Command modules register themselves on the apps above when imported.
from fpeval.cli import demo as _demo  # noqa: E402,F401
from fpeval.cli import inspect as _inspect  # noqa: E402,F401
from fpeval.cli import model_infer as _model_infer  # noqa: E402,F401
from fpeval.cli import model_weights as _model_weights  # noqa: E402,F401
from fpeval.cli import nuscenes_convert as _nuscenes_convert  # noqa: E402,F401
from fpeval.cli import nuscenes_score as _nuscenes_score  # noqa: E402,F401
from fpeval.cli import score as _score  # noqa: E402,F401
from fpeval.cli import warmup as _warmup  # noqa: E402,F401
from fpeval.cli import waymo_convert as _waymo_convert  # noqa: E402,F401
from fpeval.cli import waymo_score as _waymo_score  # noqa: E402,F401


def main() -> None:
    """Console-script entry point: run the app, turning bad input into one line + exit 1."""
    from fpeval.cli.common import fail

    try:
        app()
    except FpevalError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail("interrupted", code=130)
    except (OSError, MemoryError) as exc:
        fail(f"{type(exc).__name__}: {exc}")
