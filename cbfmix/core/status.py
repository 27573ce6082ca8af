"""Per-robot status codes carried in records (``status (T, N)``) and on the wire.

0 means the command is the exact solution of the safety filter. Every other code is a
documented fallback; a run's verdict counts robot-ticks with a nonzero status.
"""

from enum import IntEnum


class Status(IntEnum):
    OK = 0  # exact QP solved; the command satisfies every row
    RELAXED = 1  # exact QP infeasible (or solver failed): the relaxed QP was applied and a row
    #              involving this robot had to give way (CM first, then walls, OA/extra last)
    STOPPED = 2  # no usable solution (relaxed QP failed too, or non-finite input): command zero
    STALE = 3  # the robot's own input (pose) is stale: command zero (used by agent processes)
    DEGRADED = 4  # distributed: a neighbour's message was missing; the conservative rule applied
    UNCERTIFIED = 5  # distributed: the certification QP was infeasible (its shortfall handed to
    #                  the partners) or a partner's shortfall could not be absorbed


DESCRIPTIONS = {
    Status.OK: "exact solution",
    Status.RELAXED: "QP infeasible: relaxed QP applied, a row of this robot gave way",
    Status.STOPPED: "no usable solution: zero command",
    Status.STALE: "own pose stale: zero command",
    Status.DEGRADED: "neighbour message missing: conservative rule applied",
    Status.UNCERTIFIED: "certification infeasible: fallback applied",
}
