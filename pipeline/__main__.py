"""`python -m pipeline` is the `visemesh` command."""

import sys

from .cli import main

sys.exit(main())
