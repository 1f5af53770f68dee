"""`python -m jaxrt ...`: the same as the `jaxrt` command."""

import sys

from jaxrt.cli import main

sys.exit(main())
