"""``python -m fpeval``: the same as the ``fpeval`` command."""

from fpeval.cli import entry

entry()
