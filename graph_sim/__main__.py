import sys

from graph_sim.cli import main

sys.exit(main())
