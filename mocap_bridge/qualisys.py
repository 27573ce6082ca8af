"""Pose source ``qualisys``: 6DOF bodies streamed by Qualisys Track Manager (QTM) over its RT
protocol, read with the Qualisys SDK ``qtm_rt``.

The source runs ``qtm_rt`` in an asyncio loop on a thread of its own. Per connection it:

1. connects (``qtm_rt.connect`` returns None on failure instead of raising; the whole connect,
   including the protocol-version handshake, is bounded by ``timeout_s``),
2. reads QTM's 6D parameter XML and looks every configured body name up in it (the body order
   in that XML is the order of the bodies in every 6D frame),
3. streams ``6d`` frames (``allframes``), and queues each packet as it comes (no decoding in the
   event loop),
4. on a lost connection or ``timeout_s`` without a frame, disconnects and reconnects with an
   exponential backoff (``BACKOFF_MIN`` .. ``BACKOFF_MAX``), logging each attempt.

The bridge's loop decodes the queued packets (:meth:`QualisysSource.parse`): positions mm -> m,
the rotation matrix -> yaw, a body QTM reports as untracked (NaN) -> ``valid`` False (it is not
published, so its robot goes stale at its agent and stops), QTM's frame number into
``source_frame`` and its timestamp [us] into the source time. Source time is kept increasing
across QTM restarts: when QTM's timestamp goes backwards (a new measurement, a restarted QTM),
the source continues from the last stamp plus the wall time that passed, so consumers see a gap
in tracking, never time running backwards. A packet that does not decode is dropped and counted
(``malformed 6d``); a byte stream that cannot be framed any more drops the connection (counted
``malformed stream``) and reconnects.

Names missing from QTM's 6D parameters are a configuration error: at the first connection they
stop the source with a one-line error naming the scenario field (:class:`QualisysError`); after
a reconnect (QTM loaded another project) they are logged and the connection is retried.
"""

from __future__ import annotations

import asyncio
import math
import sys
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from cbfmix.mocap_bridge.source import PoseFrame, QueuedSource

from cbfmix.errors import CbfmixError
from cbfmix.protocol import ProtocolError
from cbfmix.scenario import Scenario

DEFAULT_PORT = 22223  # QTM's little-endian RT port
DEFAULT_VERSION = "1.25"
DEFAULT_TIMEOUT_S = 5.0
BACKOFF_MIN = 0.2  # [s] first retry delay after a failed or lost connection
BACKOFF_MAX = 5.0  # [s]
MAX_PACKET = 1 << 24  # [bytes] an RT packet claiming more than this is a broken stream
MM = 1e-3  # QTM positions are in mm


class QualisysError(CbfmixError):
    """The QTM setup does not match the scenario (a body name QTM does not know)."""


@dataclass(frozen=True)
class QualisysConfig:
    host: str
    bodies: tuple[str, ...]  # body name of robot i + 1
    extras: tuple[str, ...] = ()  # body name of extra agent k + 1
    port: int = DEFAULT_PORT
    version: str = DEFAULT_VERSION
    timeout_s: float = DEFAULT_TIMEOUT_S

    @classmethod
    def from_scenario(cls, scn: Scenario) -> QualisysConfig:
        """From a validated scenario's ``mocap.qualisys`` (``cbfmix check`` has checked it)."""
        q = (scn.mocap or {}).get("qualisys")
        if not isinstance(q, dict):
            raise QualisysError(f"{scn.source}: mocap.qualisys: is required for --source qualisys")
        bodies = q["bodies"]
        extras = q.get("extras") or {}
        return cls(
            host=str(q["host"]).strip(),
            bodies=tuple(str(bodies[i]).strip() for i in range(1, scn.n + 1)),
            extras=tuple(str(extras[k]).strip() for k in range(1, len(scn.extras) + 1)),
            port=int(q.get("port", DEFAULT_PORT)),
            version=str(q.get("version", DEFAULT_VERSION)),
            timeout_s=float(q.get("timeout_s", DEFAULT_TIMEOUT_S)),
        )


def yaw_from_matrix(m) -> float:
    """Yaw [rad] of a QTM rotation matrix (9 floats, column-major as QTM sends it): the angle of
    the body's x axis in the world x-y plane, atan2(R[1,0], R[0,0])."""
    return math.atan2(float(m[1]), float(m[0]))


def body_names(xml: bytes | str) -> list[str]:
    """The 6DOF body names of QTM's 6D parameter XML, in frame order."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise QualisysError(f"QTM's 6D parameters are not XML ({exc})") from None
    six = root if root.tag == "The_6D" else root.find("The_6D")
    if six is None:
        raise QualisysError("QTM's parameters have no The_6D section (no 6DOF bodies defined)")
    names = []
    for body in six.findall("Body"):
        name = body.findtext("Name")
        names.append((name or "").strip())
    return names


def resolve(cfg: QualisysConfig, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices of the robots' and extras' bodies; QualisysError naming the first field
    whose body QTM does not have."""
    index = {n: i for i, n in enumerate(names)}
    out = []
    for sec, wanted in (("bodies", cfg.bodies), ("extras", cfg.extras)):
        idx = []
        for k, name in enumerate(wanted, start=1):
            if name not in index:
                have = ", ".join(repr(n) for n in names) or "none"
                raise QualisysError(
                    f"mocap.qualisys.{sec}.{k}: body {name!r} is not in QTM's 6D parameters"
                    f" (QTM at {cfg.host}:{cfg.port} has {have})"
                )
            idx.append(index[name])
        out.append(np.array(idx, dtype=int))
    return out[0], out[1]


class _Packet:
    """What the event loop queues: the raw packet and the body indices of its connection."""

    __slots__ = ("pkt", "robots", "extras")

    def __init__(self, pkt, robots: np.ndarray, extras: np.ndarray):
        self.pkt, self.robots, self.extras = pkt, robots, extras


class _Malformed:
    """Queued by the event loop for a packet it could not frame or parse (counted there)."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason


def _install_guard(conn, on_bad: Callable[[str, bool], None]) -> bool:
    """Make qtm_rt's receiver robust to a malformed byte stream (False if qtm_rt's internals
    are not the ones this was written for; the source then runs without the guard).

    qtm_rt's receiver loops forever on a packet whose size field is below the 8-byte header,
    and one that fails to parse stays at the head of its buffer (every later read fails on it
    again). This receiver frames by the size field and dispatches each packet on its own: a
    packet that fails to parse is consumed and reported (``on_bad(reason, False)``); a size
    field that cannot be right reports ``on_bad(reason, True)`` and the connection is closed.
    """
    from qtm_rt.packet import RTheader
    from qtm_rt.receiver import Receiver

    proto = getattr(conn, "_protocol", None)
    old = getattr(proto, "_receiver", None)
    if not isinstance(old, Receiver) or not hasattr(old, "_parse_received"):
        return False

    class CheckedReceiver(Receiver):
        def data_received(self, data: bytes) -> None:
            buf = self._received_data + data
            while len(buf) >= RTheader.size:
                size, ptype = RTheader.unpack_from(buf, 0)
                if not RTheader.size <= size <= MAX_PACKET:
                    self._received_data = b""
                    on_bad("malformed stream", True)
                    if proto.transport is not None:
                        proto.transport.close()
                    return
                if len(buf) < size:
                    break
                body, buf = buf[RTheader.size : size], buf[size:]
                self._received_data = buf
                try:
                    self._parse_received(body, ptype)
                except Exception:  # noqa: BLE001 - any undecodable packet is dropped and counted
                    on_bad("malformed packet", False)
            self._received_data = buf

    new = CheckedReceiver(old._handlers)
    new._received_data = old._received_data
    proto._receiver = new
    return True


class QualisysSource(QueuedSource):
    """Frames from QTM; ``start()`` launches the connection thread, ``close()`` ends it."""

    name = "qualisys"

    def __init__(
        self,
        cfg: QualisysConfig,
        *,
        log: Callable[[str], None] | None = None,
        maxsize: int = 4096,
    ):
        super().__init__(maxsize)
        self.cfg = cfg
        self.n, self.m = len(cfg.bodies), len(cfg.extras)
        self.log = log or (lambda s: print(f"cbfmix mocap: {s}", file=sys.stderr, flush=True))
        self.connections = 0  # successful connections (streams started)
        self.attempts = 0  # connection attempts
        self.restarts = 0  # QTM timestamps went backwards: a new measurement or a restarted QTM
        self.untracked = 0  # body samples QTM reported as NaN
        self.fatal: QualisysError | None = None  # set when the source gave up (config error)
        self.guarded = False
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        # source-time continuity (consumer thread only)
        self._last_raw: float | None = None
        self._last_stamp = 0.0
        self._last_received = 0.0
        self._offset = 0.0

    def summary(self) -> str:
        return (
            f"QTM connections {self.connections} ({self.attempts} attempts), restarts"
            f" {self.restarts}, untracked body samples {self.untracked}"
        )

    # ---- lifecycle
    def start(self) -> QualisysSource:
        self._thread = threading.Thread(target=self._thread_main, name="qtm", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None:
            self._thread.join(timeout=self.cfg.timeout_s + 2.0)

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._run())
        finally:
            loop.close()

    # ---- event loop side
    async def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self._closed.is_set() and time.monotonic() < end:
            await asyncio.sleep(min(0.05, max(end - time.monotonic(), 0.0)))

    async def _run(self) -> None:
        import qtm_rt

        cfg = self.cfg
        backoff = BACKOFF_MIN
        where = f"QTM at {cfg.host}:{cfg.port}"
        while not self._closed.is_set():
            self.attempts += 1
            lost = asyncio.Event()
            try:
                conn = await asyncio.wait_for(
                    qtm_rt.connect(
                        cfg.host,
                        port=cfg.port,
                        version=cfg.version,
                        on_disconnect=lambda exc, ev=lost: ev.set(),
                        timeout=cfg.timeout_s,
                    ),
                    cfg.timeout_s,
                )
            except (TimeoutError, OSError) as exc:
                conn = None
                why = type(exc).__name__
            else:
                why = "refused or no RT handshake"
            if conn is None:
                self.log(f"{where}: no connection ({why}); retrying in {backoff:.1f} s")
                await self._sleep(backoff)
                backoff = min(2 * backoff, BACKOFF_MAX)
                continue
            try:
                streamed = await self._stream(conn, lost)
            finally:
                try:
                    if conn.has_transport():
                        conn.disconnect()
                except Exception:  # noqa: BLE001 - already gone
                    pass
            if self.fatal is not None:
                return
            if streamed:
                backoff = BACKOFF_MIN
            if not self._closed.is_set():
                self.log(f"{where}: connection lost; reconnecting in {backoff:.1f} s")
                await self._sleep(backoff)
                backoff = min(2 * backoff, BACKOFF_MAX)

    async def _stream(self, conn, lost: asyncio.Event) -> bool:
        """One connection: parameters, body lookup, streaming until lost/silent/closed. True
        if frames were streamed."""
        cfg = self.cfg
        try:
            xml = await conn.get_parameters(parameters=["6d"])
            robots, extras = resolve(cfg, body_names(xml))
        except QualisysError as exc:
            if self.connections == 0:
                self.fatal = exc
                self.log(str(exc))
            else:
                self.log(f"{exc}; retrying")
            return False
        except Exception as exc:  # noqa: BLE001 - QRTCommandException, timeout, lost link
            self.log(f"QTM 6D parameters not read ({type(exc).__name__}: {exc})")
            return False
        self.guarded = _install_guard(conn, self._on_bad)
        last = [time.monotonic()]

        def on_packet(pkt) -> None:  # event loop thread: queue only, never raise
            last[0] = time.monotonic()
            self.push(_Packet(pkt, robots, extras))

        try:
            await conn.stream_frames(frames="allframes", components=["6d"], on_packet=on_packet)
        except Exception as exc:  # noqa: BLE001 - timeout (QTM not measuring), error reply
            self.log(f"QTM streaming did not start ({type(exc).__name__}: {exc})")
            return False
        self.connections += 1
        self.log(f"QTM at {cfg.host}:{cfg.port}: streaming 6D ({self.n} robots, {self.m} extras)")
        last[0] = time.monotonic()
        while not self._closed.is_set() and not lost.is_set():
            if time.monotonic() - last[0] > cfg.timeout_s:
                self.log(f"no frame from QTM for {cfg.timeout_s:g} s")
                break
            await asyncio.sleep(0.05)
        if self._closed.is_set() and not lost.is_set():
            try:
                await asyncio.wait_for(conn.stream_frames_stop(), 1.0)
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass
        return True

    def _on_bad(self, reason: str, fatal_stream: bool) -> None:
        self.push(_Malformed(reason))

    # ---- consumer side (the bridge's loop)
    def parse(self, item: object, received: float) -> PoseFrame:
        if isinstance(item, _Malformed):
            raise ProtocolError(item.reason)
        assert isinstance(item, _Packet)
        pkt = item.pkt
        try:
            got = pkt.get_6d()
            raw = float(pkt.timestamp) * 1e-6
            number = int(pkt.framenumber)
        except Exception:  # noqa: BLE001 - truncated or inconsistent component
            raise ProtocolError("malformed 6d") from None
        if got is None:
            raise ProtocolError("no 6d component")
        info, bodies = got
        if info.body_count != len(bodies):
            raise ProtocolError("malformed 6d", "body count")
        if not math.isfinite(raw):
            raise ProtocolError("malformed 6d", "timestamp")
        p, yaw, valid = self._bodies(bodies, item.robots, with_yaw=True)
        ex, _, ex_valid = self._bodies(bodies, item.extras, with_yaw=False)
        return PoseFrame(
            stamp=self._source_time(raw, received),
            p=p,
            yaw=yaw,
            extra=ex,
            valid=valid,
            extra_valid=ex_valid,
            received=received,
            source_frame=number,
        )

    def _bodies(self, bodies, idx: np.ndarray, with_yaw: bool):
        k = len(idx)
        p = np.zeros((k, 2))
        yaw = np.zeros(k)
        valid = np.zeros(k, dtype=bool)
        for j, b in enumerate(idx):
            if b >= len(bodies):  # a body QTM stopped sending: not tracked
                continue
            pos, rot = bodies[b]
            x, y = float(pos.x) * MM, float(pos.y) * MM
            th = yaw_from_matrix(rot.matrix) if with_yaw else 0.0
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(th):
                p[j] = (x, y)
                yaw[j] = th
                valid[j] = True
            else:
                self.untracked += 1
        return p, yaw, valid

    def _source_time(self, raw: float, received: float) -> float:
        """QTM time [s] made increasing across restarts (see the module docstring)."""
        if self._last_raw is not None and raw < self._last_raw:
            self.restarts += 1
            gap = max(received - self._last_received, 1e-3)
            self._offset = self._last_stamp + gap - raw
        stamp = self._offset + raw
        self._last_raw, self._last_stamp, self._last_received = raw, stamp, received
        return stamp
