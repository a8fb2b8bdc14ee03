"""`python -m gimp_par.study`: the command; its code is gimp_par.tools.study."""

import sys

from gimp_par.tools.study import main

if __name__ == "__main__":
    sys.exit(main())
