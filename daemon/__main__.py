"""``python -m daemon --config FILE``: the daemon, as ``binpick run`` runs it, without the CLI package."""

import argparse
import sys

from daemon.run import configure, main

parser = argparse.ArgumentParser(prog="python -m daemon", description="Run the binpick daemon.")
configure(parser)
sys.exit(main(parser.parse_args()))
