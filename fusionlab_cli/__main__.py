"""``python -m fusionlab_cli``: the ``fusionlab`` command."""

import sys

from fusionlab_cli.app import main

sys.exit(main())
