"""``python -m cbfmix`` is the ``cbfmix`` command."""

import sys

from cbfmix.cli import main

sys.exit(main())
