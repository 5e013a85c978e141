import sys

from lapose.cli.main import main

sys.exit(main())
