"""`python -m gimp_par.checks`: the command; its code is gimp_par.tools.checks."""

import sys

from gimp_par.tools.checks import main

if __name__ == "__main__":
    sys.exit(main())
