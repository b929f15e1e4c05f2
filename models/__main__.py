"""`python -m models`: the data, training and evaluation command. It lives in experiments/models_cli.py, on top
of every package, because generating data and selecting policies fly the simulator, which models never imports;
this entry point is the one import of experiments under models (allowed by name in the import contract)."""
import sys

from experiments.models_cli import main

if __name__ == "__main__":
    sys.exit(main())
