"""`python -m experiments ARGS` is `sim-bridge ARGS`, from a checkout whose console scripts point elsewhere."""
import sys

from experiments.cli import main

sys.exit(main())
