"""``python -m jaxgran``: the ``jaxgran`` command line (:mod:`jaxgran.cli`)."""

import sys

from jaxgran.cli import main

sys.exit(main())
