"""``cbfmix swarm SCENARIO``: the whole swarm on this machine as separate OS processes.

Starts, each with :mod:`subprocess` (``python -m cbfmix ...``, its own process group, stdout
and stderr into a log file, never a pipe), a router on ``tls/127.0.0.1:P``, the simulator,
the operator (if the scenario has a human), one agent per robot and last the mocap bridge,
all connecting to the router. By default (``--zenoh-mode neighbours``) each agent is a peer
linked directly to its graph neighbours and the simulator, the mocap bridge (started last)
links to the simulator and every agent, the launcher is a peer they all link to, gossip is
off everywhere, and the operator is a client of the router (which routes client to peer,
not peer to peer);
``client`` puts every process behind the router, ``peer`` meshes everything through gossip
(clients get a generated JSON5 config: the processes have no mode flag). Every child gets
the Zenoh runtime of ``transport.APP_RUNTIME`` (``ZENOH_RUNTIME``, :mod:`cbfmix.transport`).
A run is secured by default (:mod:`cbfmix.security`, docs/security.md): a fresh CA and one
identity per process in a private temporary directory (outside the logs and the record,
removed at the end), every link mutual TLS, every process and the router enforcing the run's
access policy on their own links; ``--security DIR`` uses a lab's identities instead, and
``--insecure`` runs plain TCP without either (and says so).
It opens its own Zenoh session first (as described), waits on liveliness tokens until every
process has come up (on a terminal one line says who is up; the startup timeout names who is
missing), waits for tick 0's commands (the mocap bridge is started last so that every agent
hears clock 0), sends ``start`` on ``Keys.control()`` and runs until sim time reaches the
duration. Then it shuts everything down: SIGTERM to every process group (the simulator
first, the router last), SIGKILL after a grace period, every child reaped, within 2 s. The
same shutdown runs on Ctrl-C / SIGTERM and when a child exits early (the launcher names it,
its exit code and the last lines of its log, and exits non-zero; ``--after-failure S`` keeps
the others running and recorded S seconds first). The simulator gets ``--cmd-timeout`` of two
control periods (see ``CMD_TIMEOUT_PERIODS``). Every child also gets ``--parent-pid`` (the
launcher's pid): a launcher killed with SIGKILL cannot clean up, so each child watches it and
stops as on SIGTERM (zero command, token undeclared, session closed) within about 0.5 s of
its death, exiting hard 3 s later if that hangs (:mod:`cbfmix.signals`). The ``--rerun
serve`` viewer (the ``rerun`` binary) has no such flag and outlives a SIGKILLed launcher
(``--pids-file`` lists it).

While it runs it collects the run from the Zenoh traffic (truth, commands, telemetry, human
commands) and builds the foundation record (:class:`cbfmix.record.Record`) at control ticks:
``p``/``yaw``/``extra_p`` from the truth at the tick's sim step, ``u`` and ``status`` from the
agents' commands, ``u_ref`` and ``iterations`` from their telemetry, ``u_nom`` zeros (agents
do not publish it), ``h`` from the true positions with :class:`cbfmix.core.rows.RowBuilder`.
It prints the same summary as ``cbfmix simulate`` plus the achieved control rate (commanded
ticks per second of wall time, per agent) and the pose-to-command latency (command receipt
time minus the pose's ``wall`` stamp the agent returns as ``pose_wall``). ``--record DIR``
writes the record; ``summary.json`` adds ``processes`` (pids), ``latency_ms``,
``control_rate_hz``, ``tick_time_ms``, ``resources`` (CPU and memory per process) and
``failure``.

With ``--rerun`` the launcher logs the world view (:mod:`cbfmix.viz`) from the traffic it
receives, at most ``--rerun-hz`` frames per second; every child gets the run's recording id
and its own sink (``save:run.rrd`` -> ``run.agent-3.rrd`` per agent, ``serve`` -> the server's
gRPC URL), and each agent logs its own series under ``agents/<id>/``. The simulator, mocap
bridge and operator do not log: the launcher's world view already shows what they publish.

With ``--record DIR`` the record is written as the run goes (:class:`cbfmix.record.RecordWriter`):
every :data:`cbfmix.record.FLUSH_INTERVAL_S` the ticks that truth has passed by
``JOURNAL_LAG_S`` go to ``DIR/trace.journal`` and the summary so far to ``summary.json``
(``partial: true``); a SIGKILLed launcher leaves that partial record (``cbfmix plot`` reads it).

The simulator's truth is checked before it is used (:class:`TruthCheck`: the run's nonce,
increasing sequence numbers, consistent stamps near the launcher's clock, one Zenoh source);
refused truth makes the run UNTRUSTED. Agents that stop commanding make it STALLED
(:func:`cbfmix.record.stall_check`). The operator exiting is not a failure (reported as
``human.left``).

Exit codes: 0 safe run, 1 a violation, 2 usage, 3 a process failed (exited early, never came
up), 4 STALLED, 5 UNTRUSTED, 130 interrupted.

The package, one module per job:

- :mod:`~cbfmix.swarm.config`: the constants (exit codes, timeouts, rates) and the JSON5
  config of the Zenoh clients;
- :mod:`~cbfmix.swarm.arguments`: the command line;
- :mod:`~cbfmix.swarm.children`: a child process, its start, exit and log, and the shutdown
  of a set of them (process groups: :mod:`cbfmix.procs`);
- :mod:`~cbfmix.swarm.plan`: every child's command line, Zenoh wiring and identities;
- :mod:`~cbfmix.swarm.collect`: the Zenoh traffic collected into typed records, the truth
  check;
- :mod:`~cbfmix.swarm.summary`: the record, summary and verdict text, pure functions of the
  collected records;
- :mod:`~cbfmix.swarm.progress`: the start-up progress line on a terminal;
- :mod:`~cbfmix.swarm.launcher`: the run itself and :func:`run`, the command's entry point.

Everything other code imports from ``cbfmix.swarm`` is re-exported here.
"""

from cbfmix.swarm.arguments import add_arguments
from cbfmix.swarm.children import Child, resources, stop_children
from cbfmix.swarm.collect import (
    UNTRUSTED_DETAILS,
    AliveEvent,
    Collected,
    Collector,
    Command,
    HumanCommand,
    Telemetry,
    Truth,
    TruthCheck,
    report_of,
)
from cbfmix.swarm.config import (
    CLIENT_JSON5,
    CLOCK_AHEAD_S,
    CMD_TIMEOUT_PERIODS,
    DEFAULT_STARTUP_TIMEOUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_STALLED,
    EXIT_UNSAFE,
    EXIT_UNTRUSTED,
    EXIT_USAGE,
    FINAL_WAIT,
    JOURNAL_LAG_S,
    LEASE_MS,
    LOG_TAIL,
    LOOP_SLEEP,
    PEER_MAX_AGENTS,
    ROUTER_GRACE,
    ROUTER_TIMEOUT,
    STALL_TIMEOUT,
    STAMP_EPS,
    TELEMETRY_EVERY,
    TERM_GRACE,
    TICK0_AFTER_CLOCK,
    TICK0_WAIT,
    TRUTH_WALL_FUTURE,
    TRUTH_WALL_LATE,
    write_client_config,
)
from cbfmix.swarm.launcher import Launcher, SwarmError, run
from cbfmix.swarm.plan import SwarmPlan
from cbfmix.swarm.summary import (
    DEGRADED_HINT,
    build_record,
    command_summary,
    cpu_per_tick,
    dropped_total,
    exit_status,
    format_swarm,
    human_summary,
    timing_summary,
    trust_summary,
)

__all__ = [
    "CLIENT_JSON5",
    "CLOCK_AHEAD_S",
    "CMD_TIMEOUT_PERIODS",
    "DEFAULT_STARTUP_TIMEOUT",
    "DEGRADED_HINT",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_PROCESS",
    "EXIT_STALLED",
    "EXIT_UNSAFE",
    "EXIT_UNTRUSTED",
    "EXIT_USAGE",
    "FINAL_WAIT",
    "JOURNAL_LAG_S",
    "LEASE_MS",
    "LOG_TAIL",
    "LOOP_SLEEP",
    "PEER_MAX_AGENTS",
    "ROUTER_GRACE",
    "ROUTER_TIMEOUT",
    "STALL_TIMEOUT",
    "STAMP_EPS",
    "TELEMETRY_EVERY",
    "TERM_GRACE",
    "TICK0_AFTER_CLOCK",
    "TICK0_WAIT",
    "TRUTH_WALL_FUTURE",
    "TRUTH_WALL_LATE",
    "UNTRUSTED_DETAILS",
    "AliveEvent",
    "Child",
    "Collected",
    "Collector",
    "Command",
    "HumanCommand",
    "Launcher",
    "SwarmError",
    "SwarmPlan",
    "Telemetry",
    "Truth",
    "TruthCheck",
    "add_arguments",
    "build_record",
    "command_summary",
    "cpu_per_tick",
    "dropped_total",
    "exit_status",
    "format_swarm",
    "human_summary",
    "report_of",
    "resources",
    "run",
    "stop_children",
    "timing_summary",
    "trust_summary",
    "write_client_config",
]
