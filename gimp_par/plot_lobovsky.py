"""`python -m gimp_par.plot_lobovsky`: the command; its code is gimp_par.tools.plot_lobovsky."""

import sys

from gimp_par.tools.plot_lobovsky import main

if __name__ == "__main__":
    sys.exit(main())
