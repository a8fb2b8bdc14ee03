"""`python -m gimp_par.bench`: the command; its code is gimp_par.tools.bench."""

import sys

from gimp_par.tools.bench import main

if __name__ == "__main__":
    from gimp_par.run.cli import install_abort_hook

    install_abort_hook()  # an exception on one rank aborts the whole job
    sys.exit(main())
