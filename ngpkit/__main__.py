import sys

from ngpkit.cli import main

sys.exit(main())
