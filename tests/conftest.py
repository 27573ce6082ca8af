"""Test configuration: reproducible hypothesis runs, scratch dirs for tools that write to $HOME."""

import os

from hypothesis import settings

# Seeded by default so CI and a new user see the same examples; set CBFMIX_HYPOTHESIS=explore
# to let hypothesis search new ones.
settings.register_profile("seeded", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
_profile = os.environ.get("CBFMIX_HYPOTHESIS", "seeded")
settings.load_profile(_profile if _profile in ("seeded", "explore") else "seeded")
