"""`python -m gimp_par.convergence`: the command; its code is gimp_par.tools.convergence."""

import sys

from gimp_par.tools.convergence import main

if __name__ == "__main__":
    sys.exit(main())
