import sys

from leader.process import main

sys.exit(main())
