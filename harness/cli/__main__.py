"""`python -m harness.cli`: the `lkfmu` command."""

import sys

from harness.cli import main

sys.exit(main())
