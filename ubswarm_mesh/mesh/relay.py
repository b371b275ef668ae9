"""A TCP relay that delays, jitters and stalls what it forwards: a slow link for labs without ``tc netem``.

:class:`Relay` listens on one address and, for every connection it accepts,
dials the target and copies bytes both ways.  Each chunk it reads (one
``recv``: a TCP segment or a few) is written out ``delay`` later, plus a
uniform jitter in ``[-jitter, +jitter]`` (never below zero).  TCP keeps
order, so a chunk never overtakes the one before it: jitter delays some
chunks and the ones queued behind them, it does not reorder.

**Loss, honestly.**  TCP never loses a byte the application sent; on a lossy
network a lost segment is retransmitted, and the receiver sees its data late:
one retransmission timeout (``rto``, Linux's minimum is 200 ms) with the
whole stream stalled behind it.  So ``loss`` is the probability that a chunk
is held ``rto`` longer than the delay, and everything behind it waits too.
Nothing is dropped, duplicated or reordered; what a protocol on top (Zenoh,
its keep-alives and lease) sees is exactly the stall.  Not modelled: a
bandwidth limit, a congestion window shrinking after losses, loss of UDP.

Used by ``ubswarm relay`` (put one in front of a host's Zenoh listener and
let the other hosts dial the relay) and by the namespace tests, which put
one in front of every host's listener.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import re
import threading
from dataclasses import dataclass, field

__all__ = ["LinkShape", "Relay", "RelayStats", "parse_duration", "parse_fraction", "parse_hostport"]

log = logging.getLogger(__name__)

CHUNK = 65536  # bytes read at most per recv
DEFAULT_RTO_S = 0.2  # Linux's minimum retransmission timeout


def parse_duration(text: str, what: str = "duration") -> float:
    """``50ms``, ``0.2s``, ``1.5s`` -> seconds.  A unit is required (a bare 50 is ambiguous)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(ms|s)\s*", text)
    if not m:
        raise ValueError(f"{what} {text!r} is not a duration: write it with a unit, e.g. 50ms or 0.05s")
    return float(m[1]) / (1000.0 if m[2] == "ms" else 1.0)


def parse_fraction(text: str, what: str = "loss") -> float:
    """``2%`` or ``0.02`` -> 0.02, within 0..1."""
    t = text.strip()
    try:
        v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a fraction: write 2% or 0.02") from None
    if not 0.0 <= v <= 1.0 or not math.isfinite(v):
        raise ValueError(f"{what} must be within 0..100% (0..1), got {text!r}")
    return v


def parse_hostport(text: str, what: str = "address") -> tuple[str, int]:
    """``10.250.1.1:7448``, ``[::1]:7447``, ``:7448`` (every interface) -> (host, port)."""
    host, sep, port = text.strip().rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{what} {text!r} must be HOST:PORT, e.g. 10.250.1.1:7448 (port 1..65535)")
    return (host.strip("[]") or "0.0.0.0"), int(port)


@dataclass(frozen=True, slots=True)
class LinkShape:
    """What the relay does to each chunk, one way (both ways get the same)."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0  # probability that a chunk waits rto_s more (a retransmitted segment)
    rto_s: float = DEFAULT_RTO_S

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "rto_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"{name.removesuffix('_s')} must be 0..60 s, got {v!r}")
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"loss must be within 0..1, got {self.loss!r}")

    def hold(self, rng: random.Random) -> tuple[float, bool]:
        """Seconds to hold one chunk, and whether it was a "lost" one."""
        t = self.delay_s + (rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0)
        lost = self.loss > 0.0 and rng.random() < self.loss
        return max(0.0, t) + (self.rto_s if lost else 0.0), lost

    def describe(self) -> str:
        parts = [f"delay {self.delay_s * 1e3:g} ms"]
        if self.jitter_s:
            parts.append(f"jitter ±{self.jitter_s * 1e3:g} ms")
        if self.loss:
            parts.append(f"loss {self.loss * 100:g}% as {self.rto_s * 1e3:g} ms stalls")
        return ", ".join(parts)


@dataclass(slots=True)
class RelayStats:
    connections: int = 0  # accepted
    open: int = 0
    failed_dials: int = 0  # accepted, but the target refused or did not answer
    chunks: int = 0
    bytes: int = 0  # forwarded, both ways
    stalled: int = 0  # chunks held rto longer ("lost")
    held_s: list[float] = field(default_factory=list)  # the last holds applied (for checks)

    def as_dict(self) -> dict[str, int]:
        return {"connections": self.connections, "open": self.open, "failed_dials": self.failed_dials,
                "chunks": self.chunks, "bytes": self.bytes, "stalled": self.stalled}


class Relay:
    """``listen`` -> ``to``, shaped by ``shape``.  :meth:`start` runs it on a thread of its own;
    :meth:`serve` runs it in the caller's event loop."""

    MAX_HELD = 10_000  # holds kept in stats.held_s

    def __init__(self, listen: tuple[str, int], to: tuple[str, int], shape: LinkShape, *,
                 seed: int | None = None, dial_timeout_s: float = 5.0) -> None:
        self.listen = listen
        self.to = to
        self.shape = shape
        self.stats = RelayStats()
        self._rng = random.Random(seed)
        self._dial_timeout = dial_timeout_s
        self._server: asyncio.base_events.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self.address: tuple[str, int] | None = None  # bound address, once listening

    # -------------------------------------------------------------- running
    async def open(self) -> tuple[str, int]:
        self._loop = asyncio.get_running_loop()
        self._server = await asyncio.start_server(self._accept, self.listen[0], self.listen[1], reuse_address=True)
        host, port = self._server.sockets[0].getsockname()[:2]
        self.address = (host, port)
        log.info("relay %s:%d -> %s:%d (%s)", host, port, *self.to, self.shape.describe())
        return self.address

    async def serve(self) -> None:
        """Listen and relay until cancelled."""
        if self._server is None:
            await self.open()
        assert self._server is not None
        try:
            await self._server.serve_forever()
        finally:
            await self._shutdown()

    def start(self) -> tuple[str, int]:
        """Run on a daemon thread; returns the bound address once listening (raises OSError if it cannot)."""
        ready = threading.Event()
        failed: list[BaseException] = []

        def main() -> None:
            loop = asyncio.new_event_loop()
            try:
                loop.run_until_complete(self.open())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                failed.append(exc)
                ready.set()
                loop.close()
                return
            ready.set()
            try:
                loop.run_until_complete(self.serve())
            except asyncio.CancelledError:
                pass
            finally:
                loop.close()

        self._thread = threading.Thread(target=main, name="relay", daemon=True)
        self._thread.start()
        ready.wait()
        if failed:
            raise failed[0]
        assert self.address is not None
        return self.address

    def close(self) -> None:
        """Stop listening and close every relayed connection (from another thread than the relay's)."""
        loop, server = self._loop, self._server
        if loop is None or server is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop already stopped
            loop.call_soon_threadsafe(server.close)
            for t in list(self._tasks):
                loop.call_soon_threadsafe(t.cancel)
        if self._thread is not None:
            self._thread.join(timeout=10)

    async def _shutdown(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

    # ---------------------------------------------------------- connections
    async def _accept(self, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        st = self.stats
        st.connections += 1
        peer = down_w.get_extra_info("peername")
        try:
            try:
                up_r, up_w = await asyncio.wait_for(asyncio.open_connection(*self.to), self._dial_timeout)
            except (TimeoutError, OSError) as exc:
                st.failed_dials += 1
                log.warning("relay: %s connected but %s:%d did not answer: %s", peer, *self.to, exc or "timeout")
                return
            st.open += 1
            log.info("relay: %s <-> %s:%d", peer, *self.to)
            try:
                await _first_done(self._pipe(down_r, up_w), self._pipe(up_r, down_w))
            finally:
                st.open -= 1
                up_w.close()
                log.info("relay: %s closed", peer)
        except asyncio.CancelledError:
            pass
        finally:
            down_w.close()
            self._tasks.discard(task)

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Copy one way, each chunk written at its hold time, in order; then half-close."""
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        st = self.stats

        async def pump_in() -> None:
            last = 0.0
            while True:
                try:
                    data = await reader.read(CHUNK)
                except OSError:
                    data = b""
                now = loop.time()
                if not data:
                    q.put_nowait((last, b""))  # end of stream, after everything read
                    return
                hold, lost = self.shape.hold(self._rng)
                last = max(last, now + hold)
                st.stalled += lost
                if len(st.held_s) < self.MAX_HELD:
                    st.held_s.append(hold)
                q.put_nowait((last, data))

        async def pump_out() -> None:
            while True:
                at, data = await q.get()
                wait = at - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if not data:
                    if writer.can_write_eof():
                        with contextlib.suppress(OSError):
                            writer.write_eof()
                    return
                writer.write(data)
                await writer.drain()
                st.chunks += 1
                st.bytes += len(data)

        reading = asyncio.ensure_future(pump_in())
        try:
            await pump_out()
        except OSError:
            pass  # the far side reset: the connection ends
        finally:
            reading.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reading


async def _first_done(*coros: object) -> None:
    """Run both directions; when one ends (EOF or reset), give the other a moment to drain, then stop."""
    tasks = [asyncio.ensure_future(c) for c in coros]  # type: ignore[arg-type]
    try:
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        if pending:
            await asyncio.wait(pending, timeout=2.0)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
