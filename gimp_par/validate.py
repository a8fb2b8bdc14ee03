"""`python -m gimp_par.validate`: the command; its code is gimp_par.tools.validate."""

import sys

from gimp_par.tools.validate import main

if __name__ == "__main__":
    sys.exit(main())
