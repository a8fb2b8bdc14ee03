"""`python -m gimp_par.bench_transfer`: the command; its code is gimp_par.tools.bench_transfer."""

import sys

from gimp_par.tools.bench_transfer import main

if __name__ == "__main__":
    sys.exit(main())
