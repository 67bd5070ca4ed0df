"""``python -m cartpole``: the ``cartpole`` command."""
import sys

from .cli import main

sys.exit(main())
