import sys

from formation.leader.process import main

sys.exit(main())
