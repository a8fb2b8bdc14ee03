"""`python -m gimp_par.case`: the command; its code is gimp_par.config.case."""

import sys

from gimp_par.config.case import main

if __name__ == "__main__":
    sys.exit(main())
