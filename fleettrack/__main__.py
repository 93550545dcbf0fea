import sys

from fleettrack.cli import main

sys.exit(main())
