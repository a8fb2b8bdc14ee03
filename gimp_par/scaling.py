"""`python -m gimp_par.scaling`: the command; its code is gimp_par.tools.scaling."""

import sys

from gimp_par.tools.scaling import main

if __name__ == "__main__":
    sys.exit(main())
