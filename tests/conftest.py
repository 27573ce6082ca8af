"""Test configuration: reproducible hypothesis runs, and the ``processes`` / ``e2e`` markers.

Every test under tests/processes is marked ``processes`` and every test under tests/e2e ``e2e``
(the markers are registered in pyproject.toml), so the fast suite runs alone with
``python -m pytest -m "not processes and not e2e"``; plain ``python -m pytest`` runs everything.
"""

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Seeded by default so CI and a new user see the same examples; set CBFMIX_HYPOTHESIS=explore
# to let hypothesis search new ones.
settings.register_profile("seeded", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
_profile = os.environ.get("CBFMIX_HYPOTHESIS", "seeded")
settings.load_profile(_profile if _profile in ("seeded", "explore") else "seeded")

_MARKED_DIRS = {"processes": "processes", "e2e": "e2e"}  # tests/<dir> -> marker
_TESTS = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    for item in items:
        try:
            rel = Path(str(item.path)).resolve().relative_to(_TESTS)
        except ValueError:
            continue
        marker = _MARKED_DIRS.get(rel.parts[0]) if len(rel.parts) > 1 else None
        if marker is not None:
            item.add_marker(getattr(pytest.mark, marker))
