"""The launcher's child processes: one :class:`Child` per process, started, watched, stopped.

Every child is ``python -m cbfmix ...`` in a process group of its own (``start_new_session``),
its stdout and stderr into a log file (never a pipe: a full pipe would block it), stdin
``/dev/null``. :func:`stop_children` stops a set of them (SIGTERM to every group, SIGKILL after
a grace period, every child reaped: :func:`cbfmix.procs.stop_groups`); :func:`resources`
measures their CPU time and memory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cbfmix.procs import signal_group, stop_groups
from cbfmix.swarm.config import LOG_TAIL


@dataclass
class Child:
    name: str  # "router", "sim", "mocap", "operator", "agent-3", "agents-4-6"
    kind: str  # liveliness kind
    ident: int  # liveliness id
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    started: float = 0.0
    killed: bool = False  # we sent SIGKILL
    robots: tuple[int, ...] = ()  # an agent process: the robots it hosts (one token each)
    restarts: int = 0  # started again after its Zenoh declarations hung (launcher._restart)
    command: tuple[str, ...] = (sys.executable, "-m", "cbfmix")  # argv comes after it

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def token(self) -> str:
        return f"{self.kind}/{self.ident}"

    @property
    def tokens(self) -> tuple[str, ...]:
        """Every liveliness token the process declares (an agent process: one per robot)."""
        if self.robots:
            return tuple(f"{self.kind}/{r}" for r in self.robots)
        return (self.token,)

    def start(self, env: dict, *, append: bool = False) -> None:
        """Start the process (``append``: a restart, after the first attempt's log)."""
        with open(self.log, "ab" if append else "wb") as out:
            self.proc = subprocess.Popen(
                [*self.command, *self.argv],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                env=env,
                close_fds=True,
            )
        self.started = time.monotonic()

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def signal(self, sig: int) -> None:
        signal_group(self.proc, sig)  # its own group: it and anything it started

    def tail(self, n: int = LOG_TAIL) -> list[str]:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return []
        return [ln for ln in lines if ln.strip()][-n:]

    def describe_exit(self) -> str:
        rc = self.poll()
        if rc is None:
            return f"{self.name} (pid {self.pid}) is running"
        how = (
            f"killed by signal {-rc} ({signal.Signals(-rc).name})" if rc < 0 else f"exit code {rc}"
        )
        return f"{self.name} (pid {self.pid}) exited early: {how}"


def stop_children(children: list[Child], grace: float) -> None:
    """SIGTERM every running child's group, SIGKILL after ``grace``, reap them all; a child
    that needed SIGKILL is marked ``killed``."""
    started = [c for c in children if c.proc is not None]
    late = stop_groups([c.proc for c in started], grace)
    for c in started:
        if any(c.proc is p for p in late):
            c.killed = True


def resources(children: list[Child], before: dict | None = None) -> dict:
    """CPU time [s] and memory [MB] per running child (psutil, else /proc)."""
    out = {}
    try:
        import psutil
    except ImportError:  # pragma: no cover - psutil comes with rerun-sdk
        psutil = None
    targets = [(c.name, c.pid) for c in children if c.proc is not None and c.poll() is None]
    targets.append(("launcher", os.getpid()))
    for name, pid in targets:
        try:
            if psutil is not None:
                pr = psutil.Process(pid)
                ct = pr.cpu_times()
                cpu = ct.user + ct.system
                mem = pr.memory_info().rss / 2**20
                try:
                    pss = pr.memory_full_info().pss / 2**20
                except Exception:  # noqa: BLE001
                    pss = None
            else:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
                mem = int(fields[21]) * os.sysconf("SC_PAGE_SIZE") / 2**20
                pss = None
        except Exception:  # noqa: BLE001 - it may have just exited
            continue
        out[name] = {"cpu_s": cpu, "rss_mb": mem, "pss_mb": pss, "t": time.monotonic()}
    if before:
        for name, v in out.items():
            b = before.get(name)
            if b and v["t"] > b["t"]:
                v["cpu_percent"] = 100.0 * (v["cpu_s"] - b["cpu_s"]) / (v["t"] - b["t"])
    return out
