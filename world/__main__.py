import sys

from formation.world.process import main

sys.exit(main())
