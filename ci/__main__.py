"""`python -m ci --link ...`: run the emulated flight controller as its own process."""
import sys

from .board import main

sys.exit(main())
