"""``python -m formation``: the ``formation`` command."""

import sys

from formation.cli.main import main

sys.exit(main())
