"""``python -m pipeline`` = the ``lapose`` command (for a checkout without the console script)."""
import sys

from pipeline.cli.main import main

sys.exit(main())
