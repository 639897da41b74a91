"""``python -m gtpslam_env ...`` is the ``gtpslam`` command."""

import sys

from gtpslam_env.cli import main

sys.exit(main())
