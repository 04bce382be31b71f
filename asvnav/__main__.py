"""`python -m asvnav` is the same as the `asvnav` command."""

import sys

from asvnav.cli import main

sys.exit(main())
