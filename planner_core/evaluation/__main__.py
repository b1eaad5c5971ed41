"""`python -m planner_core.evaluation ...`: `heatviz eval` without the viewer package."""

import sys

from planner_core.evaluation.evaluate import main

sys.exit(main())
