"""``python -m apr_small.train``: the command line of :mod:`apr_small.course.cli`."""

import sys

from apr_small.course.cli import main

sys.exit(main())
