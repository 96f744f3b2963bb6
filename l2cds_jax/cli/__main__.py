"""`python -m l2cds_jax.cli`: the `l2cds` command."""

import sys

from l2cds_jax.cli import main

sys.exit(main())
