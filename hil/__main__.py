"""`python -m hil`: the command line (hil/cli)."""
from hil.cli.main import main

raise SystemExit(main())
