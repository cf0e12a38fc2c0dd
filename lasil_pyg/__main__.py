import sys

from lasil_pyg.cli import main

sys.exit(main())
