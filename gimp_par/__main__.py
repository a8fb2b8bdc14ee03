"""`python -m gimp_par CASE.toml`: run a case (the command line is gimp_par.run.cli)."""

import sys

from gimp_par.run.cli import main

if __name__ == "__main__":
    sys.exit(main())
