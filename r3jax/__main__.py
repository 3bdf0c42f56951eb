"""``python -m r3jax run CONFIG.yaml``: the same as the ``r3jax`` command."""

import sys

from r3jax.runner.cli import command

sys.exit(command())
