"""``python -m hil``: the ``hil`` command (:func:`hil.cli.main.console`)."""
from hil.cli.main import console

console()
