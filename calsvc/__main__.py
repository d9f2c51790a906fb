"""``python -m calsvc``: the ``calsvc`` command."""

import sys

from calsvc.cli.main import main

sys.exit(main())
