"""`python -m harness.cli ...` (what torchrun starts: `torchrun ... -m harness.cli bench ...`)."""

import sys

from harness.cli.main import main

sys.exit(main())
