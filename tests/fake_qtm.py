"""A stand-in for Qualisys Track Manager's RT server (protocol 1.25 subset), written from the RT
protocol's framing, independent of the ``qtm_rt`` client code.

Runs an asyncio TCP server on 127.0.0.1 (an ephemeral port) in a thread of its own. It answers
``version``, ``qtmversion``, ``byteorder``, ``getparameters 6d`` (an XML list of the bodies),
``streamframes ... 6d`` (then streams 6D data packets at ``rate_hz``) and ``streamframes
stop``; any other command gets an Error packet. Test controls:

- ``untrack(name, seconds)``: the body is reported as NaN (QTM's untracked) for that long;
- ``restart(down_s)``: drop every client, refuse connections for ``down_s``, then listen again
  on the same port with frame numbers and timestamps starting over (a restarted QTM);
- ``inject(raw)``: send raw bytes to every streaming client (malformed packets);
- ``frames_sent``, ``connections``: counters.

Packet: ``<uint32 size incl. 8-byte header><uint32 type>`` + body. Types: 0 error, 1 command,
2 XML, 3 data (``<int64 timestamp_us><uint32 frame><uint32 n_components>`` then components:
``<uint32 size incl. header><uint32 type>`` + body; 6D is type 5: ``<int32 bodies><int16
drop><int16 out_of_sync>`` then per body 3 float32 position [mm] and 9 float32 rotation,
column-major).
"""

from __future__ import annotations

import asyncio
import math
import struct
import threading
import time
from collections.abc import Callable

ERROR, COMMAND, XML, DATA = 0, 1, 2, 3
COMPONENT_6D = 5


def packet(ptype: int, body: bytes) -> bytes:
    return struct.pack("<II", 8 + len(body), ptype) + body


def text_packet(ptype: int, text: str) -> bytes:
    return packet(ptype, text.encode() + b"\0")


def rotation_z(yaw: float) -> list[float]:
    """Column-major 3x3 rotation about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    # columns: (c, s, 0), (-s, c, 0), (0, 0, 1)
    return [c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0]


def data_packet(timestamp_us: int, frame: int, bodies: list[tuple | None]) -> bytes:
    """A 6D data packet; a body is (x_mm, y_mm, z_mm, yaw) or None (untracked: NaN)."""
    comp = struct.pack("<ihh", len(bodies), 0, 0)
    nan = float("nan")
    for b in bodies:
        if b is None:
            comp += struct.pack("<12f", *([nan] * 12))
        else:
            x, y, z, yaw = b
            comp += struct.pack("<3f", x, y, z) + struct.pack("<9f", *rotation_z(yaw))
    comp = struct.pack("<II", 8 + len(comp), COMPONENT_6D) + comp
    return packet(DATA, struct.pack("<qII", timestamp_us, frame, 1) + comp)


def parameters_xml(names: list[str]) -> str:
    bodies = "".join(
        f"<Body><Name>{n}</Name><Enabled>true</Enabled><Color R='0' G='0' B='255'/></Body>"
        for n in names
    )
    return (
        "<QTM_Parameters_Ver_1.25><The_6D><Bodies>"
        f"{len(names)}</Bodies>{bodies}</The_6D></QTM_Parameters_Ver_1.25>"
    )


class FakeQTM:
    """``with FakeQTM(names, motion) as qtm: qtm.port ...``; ``motion(name, t) -> (x_mm, y_mm,
    yaw)`` gives each body's pose at QTM time ``t`` [s] (z is 0)."""

    def __init__(
        self,
        names: list[str],
        motion: Callable[[str, float], tuple[float, float, float]],
        rate_hz: float = 100.0,
        time_origin_us: int = 1_000_000,
    ):
        self.names = list(names)
        self.motion = motion
        self.rate_hz = rate_hz
        self.time_origin_us = time_origin_us
        self.port = 0
        self.frames_sent = 0
        self.connections = 0
        self.commands: list[str] = []
        self._untracked: dict[str, float] = {}  # name -> monotonic end
        self._writers: set[asyncio.StreamWriter] = set()
        self._streaming: set[asyncio.StreamWriter] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._epoch = time.monotonic()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True, name="fake-qtm")

    # ---- lifecycle
    def __enter__(self) -> FakeQTM:
        self._thread.start()
        assert self._ready.wait(10), "fake QTM did not start"
        return self

    def __exit__(self, *exc) -> None:
        loop = self._loop
        if loop is not None:
            fut = asyncio.run_coroutine_threadsafe(self._shutdown(), loop)
            fut.result(10)
            loop.call_soon_threadsafe(loop.stop)
        self._thread.join(10)

    def _main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        loop.run_until_complete(self._listen())
        self._ready.set()
        task = loop.create_task(self._stream_loop())
        try:
            loop.run_forever()
        finally:
            task.cancel()
            loop.run_until_complete(asyncio.gather(task, return_exceptions=True))
            loop.close()

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(self._client, "127.0.0.1", self.port or 0)
        self.port = self._server.sockets[0].getsockname()[1]
        self._epoch = time.monotonic()
        self.frame = 0

    async def _shutdown(self) -> None:
        await self._drop_all()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    async def _drop_all(self) -> None:
        for w in list(self._writers):
            w.close()
        self._writers.clear()
        self._streaming.clear()

    # ---- controls (any thread)
    def untrack(self, name: str, seconds: float) -> None:
        self._untracked[name] = time.monotonic() + seconds

    def restart(self, down_s: float = 0.5) -> None:
        async def go():
            await self._shutdown()
            await asyncio.sleep(down_s)
            await self._listen()

        asyncio.run_coroutine_threadsafe(go(), self._loop).result(10 + down_s)

    def inject(self, raw: bytes) -> None:
        def go():
            for w in list(self._streaming):
                w.write(raw)

        self._loop.call_soon_threadsafe(go)

    # ---- protocol
    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self._writers.add(writer)
        writer.write(text_packet(COMMAND, "QTM RT Interface connected"))
        try:
            while True:
                head = await reader.readexactly(8)
                size, ptype = struct.unpack("<II", head)
                body = await reader.readexactly(size - 8)
                if ptype != COMMAND:
                    writer.write(text_packet(ERROR, "Command expected"))
                    continue
                self._command(body.rstrip(b"\0").decode(), writer)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            self._writers.discard(writer)
            self._streaming.discard(writer)
            writer.close()

    def _command(self, cmd: str, writer: asyncio.StreamWriter) -> None:
        self.commands.append(cmd)
        words = cmd.split()
        low = [w.lower() for w in words]
        if low[:1] == ["version"] and len(words) == 2:
            writer.write(text_packet(COMMAND, f"Version set to {words[1]}"))
        elif low == ["qtmversion"]:
            writer.write(text_packet(COMMAND, "QTM Version is 2024.2 (fake)"))
        elif low == ["byteorder"]:
            writer.write(text_packet(COMMAND, "Byte order is little endian"))
        elif low[:1] == ["getparameters"] and "6d" in low[1:]:
            writer.write(text_packet(XML, parameters_xml(self.names)))
        elif low == ["streamframes", "stop"]:
            self._streaming.discard(writer)
        elif low[:1] == ["streamframes"] and "6d" in low[2:]:
            self._streaming.add(writer)  # no reply: the first data packet is the answer
        else:
            writer.write(text_packet(ERROR, "Parse error"))

    def _now_us(self) -> int:
        return self.time_origin_us + int((time.monotonic() - self._epoch) * 1e6)

    def frame_packet(self) -> bytes:
        t_us = self._now_us()
        now = time.monotonic()
        bodies: list[tuple | None] = []
        for name in self.names:
            if self._untracked.get(name, 0.0) > now:
                bodies.append(None)
            else:
                x, y, yaw = self.motion(name, t_us * 1e-6)
                bodies.append((x, y, 0.0, yaw))
        self.frame += 1
        return data_packet(t_us, self.frame, bodies)

    async def _stream_loop(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while True:
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            if time.monotonic() - nxt > 0.2:
                nxt = time.monotonic()
            if not self._streaming or self._server is None:
                continue
            pkt = self.frame_packet()
            for w in list(self._streaming):
                w.write(pkt)
            self.frames_sent += 1
