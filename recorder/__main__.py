import sys

from formation.recorder.process import main

sys.exit(main())
