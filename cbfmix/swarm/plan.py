"""What a swarm run starts: every child's command line, Zenoh wiring, identities, environment.

:class:`SwarmPlan` resolves the arguments of ``cbfmix swarm`` once (the scenario, the method
and schedule the agents will use, the ports, the log directory, the run's nonce and recording
id) and plans the children (:meth:`SwarmPlan._plan`, in start order: the router, the
simulator, the operator if the scenario has a human, one agent per robot, the mocap bridge
last). By default (``--zenoh-mode neighbours``) each agent is a peer linked directly to its
graph neighbours and the simulator, the mocap bridge (started last) links to the simulator and
every agent, the launcher is a peer they all link to, gossip is off everywhere, and the
operator is a client of the router (which routes client to peer, not peer to peer);
``client`` puts every process behind the router, ``peer`` meshes everything through gossip
(clients get a generated JSON5 config: :func:`cbfmix.swarm.config.write_client_config`).
Every child gets the Zenoh runtime ``transport.APP_RUNTIME`` (``ZENOH_RUNTIME``),
``--parent-pid`` (the launcher's pid) and ``--security DIR`` or ``--insecure``. Nothing here
starts a process; :class:`cbfmix.swarm.launcher.Launcher` runs the plan.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path

from cbfmix.procs import free_port
from cbfmix.protocol import Keys
from cbfmix.scenario import load_scenario
from cbfmix.swarm.children import Child
from cbfmix.swarm.config import (
    AUTO_ONE_PER_ROBOT,
    AUTO_PROCESSES_PER_CORE,
    CMD_TIMEOUT_PERIODS,
    TELEMETRY_EVERY,
    write_client_config,
)


class SwarmPlan:
    """The resolved arguments of a run and the command lines of its children."""

    def __init__(self, args: argparse.Namespace):
        from cbfmix.agent.node import default_method
        from cbfmix.viz import parse_sink

        self.t_created = time.monotonic()
        self.args = args
        self.scn_path = Path(args.scenario).resolve()
        self.scn = load_scenario(self.scn_path)
        self.method = args.method or default_method(self.scn)
        self.sink = parse_sink(args.rerun)
        self.keys = Keys(args.namespace)
        self.port = args.zenoh_port or free_port()
        # secured (the default): mutual TLS through the router only (cbfmix.security)
        self.secured = not getattr(args, "insecure", False)
        self.secrets = None  # the run's identities (RunSecrets), made in run()
        self.scheme = "tls" if self.secured else "tcp"  # of every endpoint of the run
        self.endpoint = f"{self.scheme}/127.0.0.1:{self.port}"
        self.recording_id = args.recording_id or f"cbfmix-{self.scn.name}-{uuid.uuid4().hex[:12]}"
        duration = args.duration if args.duration is not None else self.scn.sim.duration_s
        self.ticks = int(round(duration * self.scn.control.rate_hz))
        self.end_step = self.ticks * self.scn.substeps  # the run ends once truth reaches it
        self.duration = duration
        from cbfmix.team import plan_for

        # the agents resolve the same plan from the same scenario; it is passed explicitly
        plan = plan_for(self.scn, self.method, schedule=args.schedule, iterations=args.iterations)
        self.schedule = plan.schedule
        # K as the agents use it (lockstep methods with rounds only)
        self.iterations = plan.iterations if (not plan.pipelined and plan.spec.rounds) else None
        period = 1.0 / self.scn.control.rate_hz
        self.cmd_timeout = float(
            args.cmd_timeout if args.cmd_timeout is not None else CMD_TIMEOUT_PERIODS * period
        )
        self.quiet = args.quiet
        self.server = None  # the Rerun web viewer (--rerun serve), started before the plan
        self.temp_logs = False
        self.nonce = uuid.uuid4().hex  # the simulator stamps its truth with it (TruthCheck)
        if args.log_dir is not None:
            self.log_dir = Path(args.log_dir)
        elif args.record is not None:
            self.log_dir = Path(args.record) / "logs"
        else:
            self.log_dir = Path(tempfile.mkdtemp(prefix="cbfmix-swarm-"))
            self.temp_logs = True
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.zenoh_mode = args.zenoh_mode
        if self.zenoh_mode == "auto":
            self.zenoh_mode = "neighbours"
        self.zenoh_file = self._zenoh_config()
        # the agent processes: blocks (first, last) of robots, one process each
        self.hosts = agent_blocks(self.scn.n, getattr(args, "agents_per_process", "auto"))
        self.host_of = {i: h for h, (a, b) in enumerate(self.hosts) for i in range(a, b + 1)}
        self.agent_ports: dict[int, int] = {}  # neighbours mode: agent id -> its process's port
        self.hub_ports: dict[str, int] = {}  # neighbours mode: sim, mocap -> listen port
        if self.zenoh_mode == "neighbours":
            ports = [free_port() for _ in self.hosts]
            self.agent_ports = {i: ports[h] for i, h in self.host_of.items()}
            # the launcher too: it receives the truth, every command and all telemetry
            self.hub_ports = {"sim": free_port(), "mocap": free_port(), "launcher": free_port()}

    def say(self, msg: str) -> None:
        if not self.quiet:
            el = time.monotonic() - self.t_created
            print(f"cbfmix swarm [{el:5.1f} s]: {msg}", file=sys.stderr, flush=True)

    def _common(self, name: str, agent: int | None = None) -> list[str]:
        from cbfmix.viz import child_sink

        url = self.server.grpc_url if self.server is not None else None
        out = [*self._parent(), "--connect", self.endpoint, *self._security_args()]
        if self.hub_ports and name != "operator":  # the launcher listens before any child
            out += ["--connect", f"{self.scheme}/127.0.0.1:{self.hub_ports['launcher']}"]
        if agent is not None and self.zenoh_mode == "neighbours":
            out += self._agent_links(agent)
        elif name in self.hub_ports:  # sim, mocap: a peer every agent links to
            out += ["--listen", f"{self.scheme}/127.0.0.1:{self.hub_ports[name]}", "--no-gossip"]
            if name == "mocap":  # started last: it links to the simulator (its truth source;
                # the router does not forward peer to peer) and to every agent, all listening
                out += ["--connect", f"{self.scheme}/127.0.0.1:{self.hub_ports['sim']}"]
                for port in dict.fromkeys(p for _, p in sorted(self.agent_ports.items())):
                    out += ["--connect", f"{self.scheme}/127.0.0.1:{port}"]
        elif self.zenoh_file is not None:
            out += ["--zenoh-config", str(self.zenoh_file)]
        elif self.secured:  # peer mode: a secured process without --listen is a client
            out += ["--listen", f"{self.scheme}/127.0.0.1:0"]
        out += [
            "--namespace",
            self.keys.ns,
            "--recording-id",
            self.recording_id,
            "--rerun",
            child_sink(self.sink, name, url),
        ]
        return out

    def _agent_links(self, i: int) -> list[str]:
        """Neighbours mode: the process of agent i (and of the robots it hosts with i) listens
        on its port and links to the process of each graph neighbour of a hosted robot with a
        smaller first id (one link per pair of processes) and to the simulator; gossip off (the
        mocap bridge links to every agent process).
        The router does not forward between two peers (measured: a peer mocap bridge got no
        truth from a peer simulator through it), so every pair of peers that exchanges
        messages is linked directly; clients (operator, launcher) reach peers through it."""
        h = self.host_of[i]
        a, b = self.hosts[h]
        out = ["--listen", f"{self.scheme}/127.0.0.1:{self.agent_ports[a]}", "--no-gossip"]
        linked = sorted({self.host_of[j] for r in range(a, b + 1)
                         for j in self._graph_neighbours(r)} - {h})  # fmt: skip
        for g in linked:
            if g < h:
                port = self.agent_ports[self.hosts[g][0]]
                out += ["--connect", f"{self.scheme}/127.0.0.1:{port}"]
        # the commands go to the simulator (started before the agents) over a direct link;
        # the mocap bridge (started last) links to every agent itself
        out += ["--connect", f"{self.scheme}/127.0.0.1:{self.hub_ports['sim']}"]
        return out

    def _graph_neighbours(self, i: int) -> set[int]:
        """1-based ids of the robots agent i exchanges states and solver messages with."""
        if not hasattr(self, "_nbrs"):
            from cbfmix.core.distributed.view import robot_view

            self._nbrs = {}
            for r in range(self.scn.n):  # the agent's own peers (AgentNode.peers)
                v = robot_view(self.scn, r)
                ids = set(v.neighbours) | set(v.formation_neighbours)
                self._nbrs[r + 1] = {j + 1 for j in ids}
        return self._nbrs[i]

    def _security_args(self) -> list[str]:
        """Every child's ``--security DIR`` (the run's or the lab's identities) or
        ``--insecure``; each child picks its own role's identity from DIR."""
        if not self.secured:
            return ["--insecure"]
        return ["--security", str(self._security_dir())]

    def _security_dir(self) -> Path:
        if self.args.security is not None:  # a lab's identities (cbfmix identities)
            return Path(self.args.security)
        if self.secrets is None:  # a plan made outside run() (its atexit hook removes them)
            self._make_secrets()
        return self.secrets.directory

    def _make_secrets(self) -> None:
        """Secured runs: a fresh CA and one identity per process in a private temporary
        directory (not under the logs or the record), removed at the end (:meth:`run`)."""
        from cbfmix import security

        if not self.secured:
            self.say(
                "INSECURE (--insecure): plain TCP, no authentication, no access control: any"
                " process that reaches these ports can command the robots"
            )
            return
        if self.secrets is not None:  # made already (a plan before the run)
            return
        if self.args.security is None:
            roles = security.roles_for(
                self.scn.n, operator=self.scn.human is not None, hosts=self.hosts
            )
            self.secrets = security.RunSecrets(roles, acl=security.acl_config(roles, self.keys))
            what = "per-run CA and identities, removed at the end"
        else:
            what = f"the identities in {self.args.security}"
        self.launcher_identity = security.load_identity(self._security_dir(), "launcher")
        self.say(f"secured: mutual TLS ({what}); each process enforces the run's access policy")

    def _remove_secrets(self) -> None:
        if self.secrets is not None:
            self.secrets.remove()
            self.secrets = None

    def _parent(self) -> list[str]:
        """``--parent-pid`` for every child: each stops cleanly once this launcher is gone, even
        killed with SIGKILL (:mod:`cbfmix.signals`); a launcher that can clean up still does."""
        return ["--parent-pid", str(os.getpid())]

    def _zenoh_config(self) -> Path | None:
        """Client and neighbours modes: a JSON5 client config for every child that is not an
        agent in neighbours mode (the processes have no mode flag)."""
        if self.zenoh_mode not in ("client", "neighbours"):
            return None
        return write_client_config(self.log_dir / "zenoh-client.json5", self.endpoint)

    def _plan(self) -> list[Child]:
        scn, s = self.scn, str(self.scn_path)
        d = self.log_dir
        kids = [
            Child(
                "router",
                "router",
                0,
                ["router", "--listen", self.endpoint, "--namespace", self.keys.ns, *self._parent()]
                + self._security_args(),
                d / "router.log",
            )
        ]
        kids.append(
            Child(
                "sim",
                "sim",
                0,
                [
                    "sim",
                    s,
                    "--cmd-timeout",
                    repr(self.cmd_timeout),
                    "--run-nonce",
                    self.nonce,
                    *self._common("sim"),
                ],  # fmt: skip
                d / "sim.log",
            )
        )
        if scn.human is not None:
            kids.append(
                Child(
                    "operator",
                    "operator",
                    0,
                    ["operator", s, "--input", "script", *self._common("operator")],
                    d / "operator.log",
                )
            )
        for a, b in self.hosts:
            i, ids = a, (str(a) if a == b else f"{a}-{b}")
            name = f"agent-{a}" if a == b else f"agents-{a}-{b}"
            argv = ["agent", s, "--id", ids, "--method", self.method]
            argv += ["--schedule", self.schedule, "--telemetry-every", str(TELEMETRY_EVERY)]
            if self.args.iterations is not None:
                argv += ["--iterations", str(self.args.iterations)]
            if self.args.round_timeout is not None:
                argv += ["--round-timeout", repr(float(self.args.round_timeout))]
            if self.args.state_timeout is not None:
                argv += ["--state-timeout", repr(float(self.args.state_timeout))]
            kids.append(
                Child(
                    name,
                    "agent",
                    i,
                    argv + self._common(name, agent=i),
                    d / f"{name}.log",
                    robots=tuple(range(a, b + 1)),
                )
            )
        kids.append(
            Child(
                "mocap",
                "mocap",
                0,
                ["mocap", s, "--source", "sim", *self._common("mocap")],
                d / "mocap.log",
            )
        )
        return kids

    def _env(self) -> dict:
        from cbfmix.transport import use_app_runtime

        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        # Zenoh's runtimes: transport.APP_RUNTIME in every process (an explicit one wins)
        use_app_runtime(env)
        # one BLAS thread per process (unless the caller chose): every process here is
        # single-threaded numerics on tiny matrices, and N processes x cores BLAS threads only
        # compete for the same 2 cores
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        return env


def agent_blocks(n: int, per_process: int | str, cores: int | None = None) -> list[tuple[int, int]]:
    """Robots 1..n in consecutive blocks ``(first, last)``, one agent process each:
    ``per_process`` robots per block (the last may be smaller), or ``"auto"``: one robot per
    process up to ``AUTO_ONE_PER_ROBOT`` robots, else ``AUTO_PROCESSES_PER_CORE`` processes
    per core (``cores``: this machine's by default)."""
    if per_process == "auto":
        procs = AUTO_PROCESSES_PER_CORE * max(1, cores or os.cpu_count() or 1)
        per_process = 1 if n <= AUTO_ONE_PER_ROBOT else -(-n // procs)
    m = max(1, int(per_process))
    return [(a, min(a + m - 1, n)) for a in range(1, n + 1, m)]
