"""`python -m gimp_par.plot`: the command; its code is gimp_par.tools.plot."""

import sys

from gimp_par.tools.plot import main

if __name__ == "__main__":
    sys.exit(main())
