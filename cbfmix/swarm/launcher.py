"""The swarm launcher: start the planned children, wait for them, run, stop, report.

:class:`Launcher` runs a :class:`~cbfmix.swarm.plan.SwarmPlan`. It starts the router and
waits until it listens, opens its own Zenoh session (:class:`~cbfmix.swarm.collect.Collector`
subscribed), starts every other child but the mocap bridge, waits on liveliness tokens until
they are all up (on a terminal one line says who is up: :mod:`cbfmix.swarm.progress`; the
start-up timeout names who is missing), starts the mocap bridge last (so that every agent
hears clock 0), waits for tick 0's commands, sends ``start`` on ``Keys.control()`` and runs
until sim time reaches the duration. With ``--record DIR`` the record is journaled as the run
goes. Then it shuts everything down (:meth:`Launcher.shutdown`: SIGTERM to every process group,
the simulator first and the router last, SIGKILL after a grace period, every child reaped,
within 2 s), also on Ctrl-C / SIGTERM and when a child exits early, and prints the summary
(:mod:`cbfmix.swarm.summary`). :func:`run` is ``cbfmix swarm``'s entry point.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from cbfmix.protocol import ProtocolError, encode
from cbfmix.signals import on_signals
from cbfmix.swarm.children import Child, resources, stop_children
from cbfmix.swarm.collect import Collected, Collector, Truth
from cbfmix.swarm.config import (
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_USAGE,
    FINAL_WAIT,
    HUNG_RESTARTS,
    JOURNAL_LAG_S,
    LOOP_HUNG_S,
    LOOP_SLEEP,
    ROUTER_GRACE,
    ROUTER_TIMEOUT,
    STALL_TIMEOUT,
    TERM_GRACE,
    TICK0_AFTER_CLOCK,
    TICK0_WAIT,
)
from cbfmix.swarm.plan import SwarmPlan
from cbfmix.swarm.progress import StatusLine, progress_enabled, startup_line
from cbfmix.swarm.summary import (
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
from cbfmix.transport import EXIT_ZENOH_HUNG


class SwarmError(Exception):
    """A process failed (never came up, exited early, sim stalled): exit 3."""


def _arm_hang_dump() -> None:
    """(Re)start faulthandler's watchdog: every thread's stack to stderr after LOOP_HUNG_S."""
    try:
        faulthandler.dump_traceback_later(LOOP_HUNG_S, file=sys.stderr)
    except (AttributeError, OSError, ValueError):  # stderr without a file descriptor (tests)
        pass


class Launcher(SwarmPlan):
    def __init__(self, args: argparse.Namespace):
        super().__init__(args)
        self.stop = threading.Event()
        self.stop_reason = ""
        self.failure: dict | None = None
        self.children: list[Child] = []
        self.wall0 = self.wall1 = None
        self.res0: dict | None = None
        self.res1: dict = {}
        self.token_losses = 0
        self.writer = None  # RecordWriter with --record: the record as the run goes
        self.j_next = 0  # the next tick to journal
        self.j_chunks: list[dict] = []
        self.human_left: dict | None = None  # the operator exited during the run
        self.alive_at_end: set[str] = set()
        self.env: dict = {}  # the children's environment (run)
        self.restarted: list[str] = []  # children started again at start-up (_restart)
        # start-up progress on a terminal (cbfmix.swarm.progress); nothing elsewhere
        self.progress = StatusLine(sys.stderr, progress_enabled(sys.stderr, self.quiet))

    def say(self, msg: str) -> None:
        self.progress.clear()
        super().say(msg)

    def processes(self) -> dict:
        by = {c.name: c.pid for c in self.children}
        out = {
            "router": by.get("router"),
            "sim": by.get("sim"),
            "mocap": by.get("mocap"),
            "operator": by.get("operator"),
            "agent": [c.pid for c in self.children if c.kind == "agent"],
        }
        if self.server is not None and self.server.pid is not None:
            out["rerun"] = self.server.pid
        return out

    def _write_pids(self) -> None:
        if self.args.pids_file is None:
            return
        f = Path(self.args.pids_file)
        tmp = f.with_suffix(f.suffix + ".tmp")
        tmp.write_text(json.dumps(self.processes()) + "\n")
        os.replace(tmp, f)

    def _check_children(self, *, startup: bool = False) -> None:
        """A child that exited before shutdown is a failure: record it and stop the run."""
        if self.failure is not None:
            return
        for c in self.children:
            rc = c.poll()
            if rc is None:
                continue
            if startup and rc == EXIT_ZENOH_HUNG and c.restarts < HUNG_RESTARTS:
                self._restart(c)
                continue
            if c.kind == "operator" and not startup and self.wall0 is not None:
                # a human leaving is not a failure: the agents decay the human input to zero
                # and the team holds formation; it is reported in the summary
                if self.human_left is None:
                    self.human_left = {"returncode": rc, "after_s": time.time() - self.wall0}
                    self.say(f"the operator left ({c.describe_exit()}); the run goes on")
                continue
            tail = c.tail()
            msg = c.describe_exit() + (" during start-up" if startup else "")
            self.failure = {
                "message": msg,
                "name": c.name,
                "pid": c.pid,
                "returncode": rc,
                "log": str(c.log),
                "log_tail": tail,
                "t_wall": time.monotonic(),
            }
            self.progress.clear()
            print(f"cbfmix swarm: {msg}; last lines of {c.log}:", file=sys.stderr, flush=True)
            for ln in tail or ["(nothing)"]:
                print(f"    {ln}", file=sys.stderr)
            sys.stderr.flush()
            return

    def _restart(self, c: Child) -> None:
        """Start again a child whose Zenoh declarations hung at start-up (it said so and exited
        with EXIT_ZENOH_HUNG before publishing anything; cbfmix.transport.declaring)."""
        c.restarts += 1
        self.restarted.append(c.name)
        self.say(
            f"{c.name} (pid {c.pid}): its Zenoh declarations hung at start-up (a known Zenoh"
            f" deadlock); starting it again ({c.restarts} of at most {HUNG_RESTARTS})"
        )
        c.start(self.env, append=True)
        self._write_pids()

    def _abandon(self) -> None:
        """The launcher's own declarations hung: stop what it started and remove the run's
        secrets before it exits (cbfmix.transport.declaring calls this, then exits)."""
        for c in self.children:
            if c.proc is not None and c.poll() is None:
                c.signal(signal.SIGKILL)
        self._remove_secrets()

    def _start_router(self, env: dict) -> None:
        router = self.children[0]
        router.start(env)
        self._write_pids()
        timeout = max(self.args.startup_timeout, ROUTER_TIMEOUT)
        end = time.monotonic() + timeout
        while True:
            self._show_startup(set(), [router])
            try:
                if "listening on" in router.log.read_text(errors="replace"):
                    return
            except OSError:
                pass
            if router.poll() is not None:
                self._check_children(startup=True)
                raise SwarmError(self.failure["message"])
            if self.stop.is_set():
                raise SwarmError("interrupted")
            if time.monotonic() > end:
                raise SwarmError(
                    f"the router did not start listening on {self.endpoint} within"
                    f" {timeout:g} s (log: {router.log})"
                )
            time.sleep(0.02)

    def _wait_alive(self, col: Collector, wanted: list[Child], timeout: float) -> None:
        end = time.monotonic() + timeout
        need = {tok: c for c in wanted for tok in c.tokens}
        last_report = time.monotonic()
        while True:
            seen = col.ever_alive()
            missing = list({id(c): c for tok, c in need.items() if tok not in seen}.values())
            if not missing:
                return
            self._show_startup(seen, missing)
            self._check_children(startup=True)
            if self.failure is not None:
                raise SwarmError(self.failure["message"])
            if self.stop.is_set():
                raise SwarmError("interrupted")
            now = time.monotonic()
            if now > end:
                names = ", ".join(f"{c.name} (pid {c.pid}, log {c.log})" for c in missing[:10])
                more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
                raise SwarmError(
                    f"start-up timeout after {timeout:g} s: no liveliness token from {names}{more}"
                )
            if now - last_report > 5.0 and not self.progress.enabled:  # (the line says it)
                last_report = now
                names = ", ".join(c.name for c in missing[:6])
                names += " ..." if len(missing) > 6 else ""
                self.say(f"waiting for {len(missing)} of {len(need)} processes ({names})")
            time.sleep(0.02)

    def _show_startup(self, seen: set[str], waiting: list[Child]) -> None:
        """The start-up progress line (on a terminal only): who is up, who is awaited."""
        if not self.progress.enabled:
            return
        up = sum(1 for c in self.children if all(t in seen for t in c.tokens))
        line = startup_line(
            up,
            len(self.children),
            [c.token for c in waiting],
            time.monotonic() - self.t_created,
            self.progress.width(),
        )
        self.progress.show(line)

    # ---- the run
    def run(self) -> int:
        import zenoh

        from cbfmix import transport
        from cbfmix.core.rows import RowBuilder
        from cbfmix.viz import RerunServer, WorldLogger

        t_launch = time.monotonic()
        env = self.env = self._env()
        builder = RowBuilder(self.scn)
        if self.sink.kind == "serve":
            self.server = RerunServer(log_file=self.log_dir / "rerun-server.log").start()
            self.say(f"Rerun web viewer: {self.server.web_url}  (gRPC {self.server.grpc_url})")
        self._make_secrets()  # before the plan: the children's --security DIR
        self.children = self._plan()
        viz = None
        col = Collector(self.keys, self.scn, nonce=self.nonce)
        if self.args.record is not None:
            from cbfmix.record import RecordWriter
            from cbfmix.simulate import geometry

            header = {
                "scenario": self.scn.name, "method": self.method,
                "rate_hz": float(self.scn.control.rate_hz),
                "tolerance": self.scn.safety.tolerance, "h_names": list(builder.names),
                "max_speed": self.scn.safety.max_speed,
            }  # fmt: skip
            self.writer = RecordWriter(self.args.record, header, geometry(self.scn))
        try:
            self._start_router(env)
            # Zenoh's runtimes on two workers of one runtime, as in every child (before the
            # first session: they read it once): 20-24 % less of the launcher's CPU on the
            # tree (three alternated pairs, 20 s; the launcher's CPU over the simulator's went
            # from 1.29-1.33 to 1.00-1.02)
            transport.use_app_runtime()
            if self.zenoh_mode == "neighbours":  # a peer the simulator, mocap, agents link to
                conf = transport.make_config(
                    listen=[f"{self.scheme}/127.0.0.1:{self.hub_ports['launcher']}"],
                    connect=[self.endpoint],
                    gossip=False,
                )
            elif self.zenoh_mode == "client":
                conf = transport.make_config(mode="client", connect=[self.endpoint])
            else:
                conf = transport.make_config(
                    listen=[f"{self.scheme}/127.0.0.1:0"], connect=[self.endpoint]
                )
            if self.secured:
                from cbfmix import security

                ident = self.launcher_identity
                security.apply(conf, ident, acl=security.load_policy(ident))
            with transport.open_session(conf) as session:
                with transport.declaring("cbfmix swarm", on_hang=self._abandon):
                    col.subscribe(session)
                    ctl = session.declare_publisher(
                        self.keys.control(), congestion_control=zenoh.CongestionControl.BLOCK
                    )
                mocap = self.children[-1]
                first = [c for c in self.children[1:] if c is not mocap]
                for c in first:
                    c.start(env)
                self._write_pids()
                self.say(
                    f"started {len(self.children) - 1} processes on {self.endpoint}"
                    f" (logs in {self.log_dir}, recording id {self.recording_id});"
                    " waiting for them to come up"
                )
                if self.sink.enabled:  # import rerun (0.5 s) while the children start
                    viz = WorldLogger(
                        self.scn,
                        self.sink,
                        self.recording_id,
                        hz=self.args.rerun_hz,
                        grpc_url=self.server.grpc_url if self.server else None,
                        row_names=list(builder.names),
                    )
                self._wait_alive(col, self.children[:-1], self.args.startup_timeout)
                mocap.start(env)
                self._write_pids()
                left = self.args.startup_timeout - (time.monotonic() - t_launch)
                self._wait_alive(col, [mocap], max(left, 10.0))
                self.say(
                    f"all {len(self.children)} processes live after"
                    f" {time.monotonic() - t_launch:.1f} s: "
                    + ", ".join(f"{k} {v}" for k, v in self.processes().items())
                )
                if viz is not None:
                    viz.text(
                        f"swarm {self.scn.name}: {self.method}, {len(self.children)} processes"
                    )
                self._tick0(col)
                try:
                    self._loop(col, ctl, builder, viz)
                finally:
                    faulthandler.cancel_dump_traceback_later()
        except SwarmError as exc:
            if self.stop.is_set():
                self.stop_reason = "interrupted"
            elif self.failure is None:  # (a child's exit was reported when it was seen)
                self.failure = {"message": str(exc), "name": None, "pid": None, "returncode": None}
                self.progress.clear()
                print(f"cbfmix swarm: {exc}", file=sys.stderr, flush=True)
        finally:
            self.token_losses = col.lost()  # before shutdown: every token goes then
            self.alive_at_end = col.alive_now()
            self.progress.clear()
            t_down = time.monotonic()
            self.shutdown()
            self._remove_secrets()  # every child has stopped: nobody reads them any more
            self.say(f"all processes stopped in {time.monotonic() - t_down:.2f} s")
            if viz is not None:
                if self.failure:
                    viz.text(self.failure["message"], level="ERROR")
                viz.close()
            if self.server is not None:
                self._serve_hold()
                self.server.stop()
            col.drain()
        return self._report(col, builder)

    def _tick0(self, col: Collector) -> None:
        """Wait (bounded) for every agent's command of tick 0, so the record starts complete."""
        end = time.monotonic() + TICK0_WAIT
        n = self.scn.n
        clock_seen = False
        while time.monotonic() < end and not self.stop.is_set():
            col.drain()
            if all((i, 0) in col.data.cmd for i in range(1, n + 1)):
                return
            if not clock_seen and col.data.clock_tick >= 0:  # clock 0 is out: a short wait
                clock_seen = True
                end = min(end, time.monotonic() + TICK0_AFTER_CLOCK)
            self._check_children()
            if self.failure is not None:
                raise SwarmError(self.failure["message"])
            time.sleep(0.01)
        got = sum((i, 0) in col.data.cmd for i in range(1, n + 1))
        self.say(f"tick 0: {got} of {n} agents commanded before start (going on)")

    def _loop(self, col: Collector, ctl, builder, viz) -> None:
        data = col.data
        seq = 0
        started = False
        t_start_sent = -1e9
        t_last_truth_change = time.monotonic()
        last_step = -1
        fail_end = None
        end_reached_at = None
        t_sent0 = time.monotonic()
        progress_next = time.monotonic() + 2.0
        armed = -1e9
        while True:
            now = time.monotonic()
            if now - armed > 1.0:  # a loop stuck for LOOP_HUNG_S prints every thread's stack
                _arm_hang_dump()
                armed = now
            col.drain()
            self._journal(col, builder)
            lt = data.last_truth
            step = lt.step if lt is not None else -1
            if step != last_step:
                last_step = step
                t_last_truth_change = now
            if not started and step > 0:
                started = True
                self.wall0 = time.time()
                self.res0 = resources(self.children)
                k = self.iterations
                self.say(
                    f"running {self.duration:g} s of sim time ({self.method}, {self.schedule}"
                    f"{'' if k is None else f', K = {k}'})"
                )
            if not started and now - t_start_sent > 0.25:  # resend until sim time moves
                if now - t_sent0 > STALL_TIMEOUT:
                    raise SwarmError(
                        f"the simulator did not start within {STALL_TIMEOUT:g} s of"
                        f" the start command (log: {self.children[1].log})"
                    )
                ctl.put(encode("control", id=0, seq=seq, stamp=0.0, command="start"))
                seq += 1
                t_start_sent = now
            if started and now - t_last_truth_change > STALL_TIMEOUT:
                raise SwarmError(
                    f"sim time stopped advancing for {STALL_TIMEOUT:g} s at step {step}"
                )
            if viz is not None and lt is not None and viz.due(now):
                self._viz_frame(viz, data, builder, lt)
            # end of the run
            if step >= self.end_step and end_reached_at is None:
                end_reached_at = now
                self.wall1 = time.time()
                self.res1 = resources(self.children, self.res0)
            if end_reached_at is not None:
                k = self.ticks - 1
                done = all(
                    (i, k) in data.cmd for i in range(1, self.scn.n + 1) if self._agent_alive(i)
                )
                if done or now - end_reached_at > FINAL_WAIT:
                    self.stop_reason = "done"
                    return
            if self.stop.is_set():
                self.stop_reason = "interrupted"
                self.say("interrupted: shutting down")
                self.wall1 = self.wall1 or time.time()
                self.res1 = self.res1 or resources(self.children, self.res0)
                return
            self._check_children()
            if self.failure is not None and fail_end is None:
                fail_end = now + max(0.0, self.args.after_failure)
                if self.args.after_failure > 0:
                    self.say(f"keeping the others running for {self.args.after_failure:g} s")
            if fail_end is not None and now >= fail_end:
                self.stop_reason = "failure"
                self.wall1 = self.wall1 or time.time()
                self.res1 = self.res1 or resources(self.children, self.res0)
                return
            if started and now > progress_next and not self.quiet and sys.stderr.isatty():
                progress_next = now + 2.0
                self.say(f"t = {step / self.scn.sim.rate_hz:6.2f} s")
            time.sleep(LOOP_SLEEP)

    def _journal(self, col: Collector, builder) -> None:
        """With --record, every FLUSH_INTERVAL_S: the ticks that truth has passed by
        JOURNAL_LAG_S (their commands are in by then) to the journal, and the summary so far."""
        w = self.writer
        if w is None or not w.due():
            return
        from cbfmix.record import Record

        d = col.data
        lt = d.last_truth
        lag = int(math.ceil(JOURNAL_LAG_S * self.scn.control.rate_hz))
        k_hi = min(self.ticks, lt.step // self.scn.substeps + 1 - lag) if lt is not None else 0
        if k_hi > self.j_next:
            part = build_record(self.scn, self.method, d, k_hi, builder=builder, start=self.j_next)
            if part.steps:
                arrays = part.arrays()
                w.append(arrays)
                self.j_chunks.append(arrays)
                self.j_next += part.steps
        if not self.j_chunks:
            w.flush()
            return
        so_far = {k: np.concatenate([c[k] for c in self.j_chunks]) for k in self.j_chunks[0]}
        rec = Record.from_arrays(w.header, so_far, {})
        rec.partial = True
        rec.extra_summary = command_summary(so_far, so_far["status"])
        rec.extra_summary.update(self._trust_summary(col))
        rec.extra_summary.update(
            {
                "processes": self.processes(),
                "agent_processes": [list(b) for b in self.hosts],
                "failure": self.failure_public(),
                "stopped": "running",
                "recording_id": self.recording_id,
                "schedule": self.schedule,
                "iterations_k": self.iterations,
            }
        )
        w.flush(rec.summary())

    def _trust_summary(self, col: Collector) -> dict:
        """Untrusted truth, refusals and the human operator: what only the launcher saw."""
        human = None
        if self.scn.human is not None:
            human = human_summary(
                col.data.human, left=self.human_left, alive_at_end=self.alive_at_end
            )
        return trust_summary(col.data, col.truth_check.source, human)

    def _agent_alive(self, i: int) -> bool:
        c = next((c for c in self.children if c.kind == "agent" and i in c.robots), None)
        return c is not None and c.poll() is None

    def _viz_frame(self, viz, data: Collected, builder, lt: Truth) -> None:
        step, p, yaw, ex, wall, recv = lt.step, lt.p, lt.yaw, lt.extra, lt.wall, lt.recv
        n = self.scn.n
        tick = step // self.scn.substeps
        u = np.zeros((n, 2))
        u_ref = np.zeros((n, 2))
        it = np.full(n, np.nan)
        st = np.full(n, np.nan)
        lat = np.full(n, np.nan)
        for i in range(n):
            for k in (tick, tick - 1, tick - 2):  # the newest tick that has telemetry
                tel = data.tel.get((i + 1, k))
                if tel is not None:
                    u[i], u_ref[i] = tel.u, tel.u_ref
                    it[i], st[i] = tel.iterations, tel.step_us / 1e3
                    c = data.cmd.get((i + 1, k))
                    if c is not None and c.pose_wall is not None:
                        lat[i] = c.latency_ms
                    break
        hum = np.array([data.human[-1].vx, data.human[-1].vy]) if data.human else None
        try:
            h = builder.values(p, ex if len(self.scn.extras) else None)
            viz.frame(
                tick=tick,
                t=step / self.scn.sim.rate_hz,
                p=p,
                yaw=yaw,
                extra_p=ex if len(ex) else None,
                h=h,
                human=hum,
                u=u,
                u_ref=u_ref,
                iterations=it,
                step_ms=st,
                pose_to_cmd_ms=lat,
                truth_age_ms=1e3 * (recv - wall),
            )
        except Exception as exc:  # noqa: BLE001 - logging must never end the run
            print(f"cbfmix swarm: rerun logging failed, disabled: {exc}", file=sys.stderr)
            viz.enabled = False

    def _serve_hold(self) -> None:
        """With ``--rerun serve`` on a terminal, keep the viewer up until Ctrl-C."""
        if not (sys.stdin.isatty() and sys.stderr.isatty()) or self.stop_reason == "interrupted":
            return
        print(
            f"cbfmix swarm: run over; the viewer stays at {self.server.web_url} - Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        self.stop.clear()
        self.stop.wait()

    def shutdown(self) -> None:
        """Every child stopped and reaped: router last; SIGKILL after the grace period."""
        others = [c for c in self.children if c.kind != "router"]
        sim = [c for c in others if c.kind == "sim"]
        for c in sim:  # freeze the plant first: nothing moves while the controllers go
            c.signal(signal.SIGTERM)
        stop_children(others, TERM_GRACE)
        stop_children([c for c in self.children if c.kind == "router"], ROUTER_GRACE)

    # ---- the report
    def _report(self, col: Collector, builder) -> int:
        data = col.data
        rec = build_record(self.scn, self.method, data, self.ticks, builder=builder)
        timing = timing_summary(self.scn, data, self.ticks, self.wall0, self.wall1)
        per_agent = timing.pop("per_agent")
        res = self.res1 or {}
        hosts = {i: c for c in self.children if c.kind == "agent" for i in c.robots}
        for a in per_agent:
            c = hosts.get(a["id"])
            r = res.get(c.name, {}) if c is not None else {}
            k = len(c.robots) if c is not None else 1
            # a process that hosts k robots: each agent's share is 1/k of it
            a["process"] = c.name if c is not None else None
            for f in ("cpu_percent", "rss_mb", "pss_mb"):
                a[f] = r.get(f) / k if r.get(f) is not None else None
        rec.extra_summary.update(timing)
        cpu = cpu_per_tick(
            res, steps=self.ticks, wall_s=timing["control_rate_hz"]["wall_s"],
            robots=self.scn.n, cores=os.cpu_count(),
        )  # fmt: skip
        rec.extra_summary.update(
            {
                "processes": self.processes(),
                "cpu_ms_per_tick": cpu,
                "agent_processes": [list(b) for b in self.hosts],
                "per_agent": per_agent,
                "resources": {
                    k: {kk: vv for kk, vv in v.items() if kk != "t"} for k, v in res.items()
                },
                "agents_dropped": dropped_total(data),
                "failure": self.failure_public(),
                **self._trust_summary(col),
                "stopped": self.stop_reason or ("failure" if self.failure else "?"),
                "recording_id": self.recording_id,
                "rerun": str(self.sink),
                "zenoh": {
                    "router": self.endpoint,
                    "mode": self.zenoh_mode,
                    # mutual TLS + access policy (cbfmix.security), or --insecure
                    "security": "mtls" if self.secured else "insecure",
                    "liveliness_losses": self.token_losses,
                },
                "iterations_k": self.iterations,
                "schedule": self.schedule,
                "cmd_timeout_s": self.cmd_timeout,
                "logs": str(self.log_dir),
            }
        )
        summary = rec.summary()
        if self.writer is not None:
            self.writer.finish(rec)  # trace.npz, summary.json, meta.json; the journal goes
        if self.args.json:
            print(json.dumps(summary))
        elif not self.quiet:
            from cbfmix.record import format_summary

            if rec.steps:
                print(format_summary(summary))
                print(format_swarm(summary))
            else:
                print("cbfmix swarm: no tick was recorded", file=sys.stderr)
            if self.args.record is not None:
                print(
                    f"record written to {self.args.record}/ (summary.json, trace.npz, meta.json,"
                    f" logs/); plot with: cbfmix plot {self.args.record}"
                )
            if self.sink.kind == "save":
                print(f"rerun recording: {self.sink.target} (recording id {self.recording_id})")
        rc = exit_status(summary, stop_reason=self.stop_reason, failure=self.failure)
        if self.temp_logs:
            if rc == EXIT_OK:
                shutil.rmtree(self.log_dir, ignore_errors=True)
            else:
                print(f"cbfmix swarm: child logs kept in {self.log_dir}", file=sys.stderr)
        return rc

    def failure_public(self) -> dict | None:
        if self.failure is None:
            return None
        return {k: v for k, v in self.failure.items() if k != "t_wall"}


def run(args: argparse.Namespace) -> int:
    from cbfmix.viz import VizError

    if args.iterations is not None and args.iterations < 0:
        print("cbfmix swarm: --iterations must be >= 0", file=sys.stderr)
        return EXIT_USAGE
    if not args.startup_timeout > 0:
        print("cbfmix swarm: --startup-timeout must be > 0", file=sys.stderr)
        return EXIT_USAGE
    try:
        launcher = Launcher(args)
    except VizError as exc:
        print(f"cbfmix swarm: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ProtocolError as exc:  # a bad --namespace
        print(f"cbfmix swarm: --namespace: {exc}", file=sys.stderr)
        return EXIT_USAGE
    sys.setswitchinterval(0.0005)  # receipt stamps are taken in Zenoh callbacks (gotcha 8)

    def on_signal() -> None:  # SIGINT, SIGTERM (main thread only: cbfmix.signals)
        launcher.stop_reason = launcher.stop_reason or "interrupted"
        launcher.stop.set()

    with on_signals(on_signal):
        try:
            return launcher.run()
        except VizError as exc:  # the Rerun server would not start (nothing else was started)
            print(f"cbfmix swarm: {exc}", file=sys.stderr)
            return EXIT_PROCESS
