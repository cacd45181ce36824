"""``python -m kerb.apps.cli``: the ``kerb`` command."""

import sys

from kerb.apps.cli.main import main

sys.exit(main())
