"""``python -m services.cli``: the ``neurogaze`` command."""

import sys

from services.cli import main

sys.exit(main())
