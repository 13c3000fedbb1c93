"""`python -m hil.cli`: the command line, as `hil`."""
from hil.cli.main import main

raise SystemExit(main())
