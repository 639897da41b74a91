"""``python -m gtpslam_env.cli``: the ``gtpslam`` command line."""

import sys

from gtpslam_env.cli import main

sys.exit(main())
