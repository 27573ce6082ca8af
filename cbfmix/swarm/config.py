"""The swarm launcher's constants (exit codes, timeouts, rates) and the Zenoh client config.

Every number the launcher's behaviour depends on is here, with why it has its value; the
modules of :mod:`cbfmix.swarm` import them from here. :func:`write_client_config` writes the
JSON5 config of the children that are Zenoh clients of the run's router (the processes have no
mode flag).
"""

from __future__ import annotations

from pathlib import Path

EXIT_OK, EXIT_UNSAFE, EXIT_USAGE, EXIT_PROCESS, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
DEFAULT_STARTUP_TIMEOUT = 90.0  # [s] wall: 50 agents importing numpy/scipy/piqp on 2 cores
ROUTER_TIMEOUT = 30.0  # [s] wall: the router alone (it imports little)
TERM_GRACE = 1.2  # [s] SIGTERM -> SIGKILL; with the router's own 0.5 s the total stays < 2 s
ROUTER_GRACE = 0.4
TICK0_WAIT = 5.0  # [s] wall: wait for clock 0 and every agent's tick-0 command before "start"
TICK0_AFTER_CLOCK = 1.0  # [s] wall: ... but at most this long once clock 0 was seen
STALL_TIMEOUT = 10.0  # [s] wall without sim time advancing: the run has failed
# [s] wall: the launcher's own loop stuck this long (it did once, for 400 s, next to another
# swarm; not reproduced) dumps every thread's stack to stderr, to say where
LOOP_HUNG_S = 3 * STALL_TIMEOUT
FINAL_WAIT = 0.5  # [s] wall: after the last tick, wait this long for its commands
LOG_TAIL = 12
# a child whose Zenoh declarations hung at start-up (it exits with transport.EXIT_ZENOH_HUNG)
# is started again up to this many times before the run fails
HUNG_RESTARTS = 2
# --agents-per-process auto (the default): one process per
# robot up to AUTO_ONE_PER_ROBOT robots (k5 keeps its latency: co-hosted nodes run one after
# the other), and for bigger teams AUTO_PROCESSES_PER_CORE agent processes per core, the robots
# in consecutive blocks. Each process costs a Zenoh session, an interpreter and its wake-ups;
# measured side by side in benchmarks/bench_swarm.py --hosting (README, "Swarm scale")
AUTO_ONE_PER_ROBOT = 8
AUTO_PROCESSES_PER_CORE = 2
PEER_MAX_AGENTS = 8  # before neighbours mode: --zenoh-mode auto meshed up to this many agents
LEASE_MS = 1000  # as transport.make_config: a hung process is noticed in about 1 s
# Every child in client mode talks to the router only (config/zenoh/swarm-client.json5 is the
# same file with a fixed port). In peer mode, gossip meshes every pair of processes: at N = 50
# that is ~1500 TCP links whose keep-alives and declarations starved 2 cores (load average
# above 100, liveliness tokens flapping for minutes as 1 s leases expired); through the router
# it is one link per process, for about 0.1 ms more per hop.
# The low-latency transport with QoS off (both ends of a link must agree, so the router has it
# too): measured about 1.5-2x cheaper per exchange than the default (bench_transport_floor.py).
CLIENT_JSON5 = """{{
  // cbfmix swarm: a child process in client mode, connected to the launcher's router only
  mode: "client",
  connect: {{ endpoints: ["{endpoint}"] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  timestamping: {{ enabled: true }},
  transport: {{
    link: {{ tx: {{ lease: {lease} }} }},
    unicast: {{ lowlatency: true, qos: {{ enabled: false }} }},
  }},
}}
"""
LOOP_SLEEP = 0.02  # [s] the launcher's loop; receipt times are taken as samples arrive
# truth samples the launcher holds between two drains (20 s at 200 Hz); past that the oldest
# are dropped and their ticks count as truth gaps in the summary
TRUTH_RING = 4096
# commands the launcher holds between two drains: about a minute of the 21-robot tree's (a
# full ring drops its oldest, which the summary then counts as missing)
CMD_RING = 65536
EXIT_STALLED, EXIT_UNTRUSTED = 4, 5  # the verdict codes (cbfmix.record.exit_code)
# Truth (the simulator's ground truth, the basis of the verdict) is checked before it is used;
# a message that fails a check is refused and makes the run UNTRUSTED. Same machine, same
# clock: a truth published more than TRUTH_WALL_FUTURE ahead of its receipt, or received more
# than TRUTH_WALL_LATE after its publication (STALL_TIMEOUT: later than that the run has failed
# anyway), has an invalid stamp.
TRUTH_WALL_FUTURE = 1.0  # [s]
TRUTH_WALL_LATE = 10.0  # [s]
STAMP_EPS = 1e-6  # [s] truth stamp vs step / sim.rate_hz
CLOCK_AHEAD_S = 1.0  # [s] sim time: a clock tick further ahead of the truth is not used
JOURNAL_LAG_S = 0.5  # [s] sim time: a tick is journaled once truth is this far past it
# The simulator holds a robot's latest command until it is this many control periods old. A
# command is computed for one period (the CBF's sampled-data argument assumes it is applied for
# one tick); the sim's own default (0.25 s, 12 periods at 50 Hz) let a robot whose agent fell
# behind coast on a stale command while its neighbours had stopped, and that broke a CM row
# (measured: k5_huil, admm K = 5, loaded machine, h down to -0.68). Two periods tolerate one
# late command (jitter) and stop the robot after a missed tick.
CMD_TIMEOUT_PERIODS = 2.0
TELEMETRY_EVERY = 10  # agents publish their full telemetry every this many ticks


def write_client_config(path: Path, endpoint: str) -> Path:
    """:data:`CLIENT_JSON5` for the router at ``endpoint``, written to ``path``."""
    path.write_text(CLIENT_JSON5.format(endpoint=endpoint, lease=LEASE_MS))
    return path
