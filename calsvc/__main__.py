"""``python -m calsvc``: the ``calsvc`` command."""

import sys

try:
    from calsvc.cli.main import main
except KeyboardInterrupt:  # Ctrl-C while the entry point itself is being imported
    print("calsvc: interrupted", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
