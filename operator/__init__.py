"""cbfmix.operator: sources of the human's command (scripted legs now; keyboard teleop later).

Importable as ``cbfmix.operator``; a top-level ``operator`` would clash with the standard
library module of that name, which CPython loads at start-up.
"""

from cbfmix.operator.sources import ScriptSource

__all__ = ["ScriptSource"]
