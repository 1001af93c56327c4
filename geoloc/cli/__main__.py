"""`python -m geoloc.cli ...`: the same as the `geoloc` console command."""

import sys

from geoloc.cli import main

sys.exit(main())
