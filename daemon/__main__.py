"""``python -m daemon --config FILE``: the same as ``binpick run``."""

import sys

from tools.cli import main

sys.exit(main(["run", *sys.argv[1:]]))
