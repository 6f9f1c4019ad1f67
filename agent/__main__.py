import sys

from formation.agent.process import main

sys.exit(main())
