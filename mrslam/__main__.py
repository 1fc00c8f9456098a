import sys

from mrslam.cli import main

sys.exit(main())
