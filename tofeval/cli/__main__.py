"""``python -m tofeval.cli``: the same command line as the ``tofeval`` script."""

from tofeval.cli.main import main

main()
