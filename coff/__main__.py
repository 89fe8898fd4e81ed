import sys

from coff.cli.main import main

sys.exit(main())
