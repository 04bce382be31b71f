"""`python -m asvnav` is the same as the `asvnav` command."""

import sys

from asvnav.cli import main, settle_interrupt

rc = main()
# main returned: any KeyboardInterrupt was handled (exit code 130). Under `python -m` a caught
# one can still make the interpreter kill itself with SIGINT at exit: see settle_interrupt.
settle_interrupt()
sys.exit(rc)
