"""``python -m tibin``: the ``tibin`` command (:mod:`tibin.cli`)."""

import sys

from .cli import main

sys.exit(main())
