"""The one root of every error cbfmix raises on purpose, so callers can catch ours only."""


class CbfmixError(Exception):
    """Base class: the message says what is wrong and what to check."""


class SolverError(CbfmixError):
    """A QP solver misbehaved in a way the fallback chain could not absorb."""


class UsageError(CbfmixError):
    """A request that cannot be run as asked (bad option combination); commands exit 2."""
