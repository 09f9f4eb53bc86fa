import sys

from peng_geo.cli import main

sys.exit(main())
