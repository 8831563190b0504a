"""The bus: typed publish/subscribe, queries and liveliness over Zenoh, for asyncio.

zenoh-python's API is callbacks and channels (its asyncio API was dropped upstream), so this is
the one place that bridges to asyncio: a Zenoh callback hands each sample to the event loop with
``loop.call_soon_threadsafe`` and a bounded :class:`Subscription` queue keeps it, with the policy
of the stream's :mod:`~telepick.qos` class (sensor streams keep the newest, commands keep all).

Services only ever see::

    async for frame in bus.subscribe(keys.capture_rgbd(cell), RGBDFrame):
        bus.publish(keys.fusion_frame(cell), stats)

Two implementations share one interface: :class:`ZenohBus` (real sessions) and
:class:`InMemoryBus` (one process, no network: unit tests and offline runs).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

from .codec import decode, encode, encoding_for
from .config import BusSettings, zenoh_config
from .errors import BusError, DecodeError, QueryError, TelepickError
from .messages import Message
from .qos import EVENT, Qos, QueuePolicy, qos_for_key

__all__ = [
    "Bus",
    "InMemoryBus",
    "LivelinessChange",
    "RawSample",
    "Request",
    "Subscription",
    "Token",
    "ZenohBus",
    "open_bus",
]

log = logging.getLogger("telepick.bus")

T = TypeVar("T")
M = TypeVar("M", bound=Message)

RAW_ENCODING = "zenoh/bytes"


@dataclass(frozen=True, slots=True)
class RawSample:
    """A payload as it arrived: key, bytes, encoding string, receive time."""

    key: str
    payload: bytes
    encoding: str
    received_nanos: int


@dataclass(frozen=True, slots=True)
class LivelinessChange:
    """A liveliness token appeared (``alive``) or disappeared."""

    key: str
    alive: bool


@dataclass(slots=True)
class Request:
    """A query as a served handler sees it."""

    key: str
    parameters: dict[str, str]
    payload: bytes | None
    encoding: str | None

    def decode(self, model: type[M]) -> M:
        """The query's payload as ``model``; raises DecodeError if there is none or it is bad."""
        if self.payload is None:
            raise DecodeError(f"query on {self.key} carries no {model.schema_name} payload")
        return decode(self.payload, model, encoding=self.encoding)


Reply = Message | tuple[str, Message]
Handler = Callable[[Request], Awaitable[Reply | None] | AsyncIterator[Reply]]


class Subscription(Generic[T]):
    """A bounded receive queue fed from Zenoh's threads, read with ``async for``.

    Undecodable payloads are counted in ``rejected``, logged with their reason and skipped;
    items pushed out of a full queue are counted in ``dropped``.
    """

    def __init__(
        self,
        key: str,
        qos: Qos,
        convert: Callable[[Any], T],
        on_close: Callable[[], None] | None = None,
    ) -> None:
        self.key = key
        self.received = 0
        self.dropped = 0
        self.rejected = 0
        self._qos = qos
        self._convert = convert
        self._on_close = on_close
        self._items: deque[Any] = deque()
        self._ready = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        self._closed = False
        # Items from other threads wait here; one loop wake-up drains all that arrived meanwhile
        # (deque appends are atomic, so no lock is needed).
        self._inbox: deque[Any] = deque()
        self._wakeup_pending = False

    # Called from any thread.
    def push_threadsafe(self, item: Any) -> None:
        if self._closed:
            return
        self._inbox.append(item)
        if not self._wakeup_pending:
            self._wakeup_pending = True
            with contextlib.suppress(RuntimeError):  # the loop is closing
                self._loop.call_soon_threadsafe(self._drain_inbox)

    def _drain_inbox(self) -> None:
        self._wakeup_pending = False
        while self._inbox:
            self.push(self._inbox.popleft())

    # Called in the loop's thread.
    def push(self, item: Any) -> None:
        if self._closed:
            return
        self.received += 1
        if len(self._items) >= self._qos.depth:
            self.dropped += 1
            if self._qos.queue is QueuePolicy.KEEP_NEWEST:
                self._items.popleft()
            else:
                log.error("receive queue of %s is full (%d): sample lost", self.key, self._qos.depth)
                return
        self._items.append(item)
        self._ready.set()

    def end(self) -> None:
        """No more items will come (any thread); iteration stops once the queue is empty."""
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._end)

    def _end(self) -> None:
        self._drain_inbox()
        self._closed = True
        self._ready.set()

    def close(self) -> None:
        """Stop receiving (undeclares the underlying subscriber)."""
        if not self._closed:
            self._closed = True
            self._items.clear()
            self._ready.set()
            if self._on_close:
                self._on_close()

    def __aiter__(self) -> Subscription[T]:
        return self

    async def __anext__(self) -> T:
        while True:
            while not self._items:
                if self._closed:
                    raise StopAsyncIteration
                self._ready.clear()
                await self._ready.wait()
            item = self._items.popleft()
            try:
                return self._convert(item)
            except DecodeError as error:
                self.rejected += 1
                log.warning("dropped a payload on %s: %s", getattr(item, "key", self.key), error)

    async def next(self, timeout_s: float | None = None) -> T:
        """The next item, or TimeoutError."""
        return await asyncio.wait_for(self.__anext__(), timeout_s)

    def __enter__(self) -> Subscription[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Token(Protocol):
    def undeclare(self) -> None: ...


class Bus(Protocol):
    """What services use; :class:`ZenohBus` and :class:`InMemoryBus` implement it."""

    cell: str

    def publish(self, key: str, message: Message, *, qos: Qos | None = None) -> None: ...
    def publish_raw(self, key: str, payload: bytes, *, encoding: str = RAW_ENCODING, qos: Qos | None = None) -> None: ...
    def subscribe(self, key: str, model: type[M], *, qos: Qos | None = None) -> Subscription[M]: ...
    def subscribe_raw(self, key: str, *, qos: Qos | None = None) -> Subscription[RawSample]: ...
    def query(
        self, selector: str, model: type[M], *, payload: Message | None = None, timeout_s: float = 5.0
    ) -> Subscription[M]: ...
    def serve(self, key: str, handler: Handler) -> Token: ...
    def declare_token(self, key: str) -> Token: ...
    def watch_liveliness(self, key: str) -> Subscription[LivelinessChange]: ...
    async def alive(self, key: str, *, timeout_s: float = 2.0) -> list[str]: ...
    def counters(self) -> dict[str, int]: ...
    async def close(self) -> None: ...


class _Served:
    """Shared handling of served queries: run the handler, reply, never crash."""

    def __init__(self) -> None:
        self._tasks: set[asyncio.Task[None]] = set()

    def spawn(self, coro: Awaitable[None]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    @staticmethod
    async def replies(handler: Handler, request: Request) -> AsyncIterator[Reply]:
        result = handler(request)
        if inspect.isasyncgen(result) or hasattr(result, "__aiter__"):
            async for reply in result:  # type: ignore[union-attr]
                yield reply
        else:
            reply = await result  # type: ignore[misc]
            if reply is not None:
                yield reply


def _reply_key(served_key: str, request_key: str, reply: Reply) -> tuple[str, Message]:
    if isinstance(reply, tuple):
        return reply
    concrete = request_key if "*" not in request_key else served_key
    return concrete, reply


def _decoder(model: type[M]) -> Callable[[RawSample], M]:
    return lambda raw: decode(raw.payload, model, encoding=raw.encoding)


class _Counters:
    def __init__(self) -> None:
        self._subscriptions: list[Subscription[Any]] = []
        self.query_errors = 0

    def track(self, sub: Subscription[Any]) -> None:
        self._subscriptions = [s for s in self._subscriptions if not s._closed]
        self._subscriptions.append(sub)

    def snapshot(self) -> dict[str, int]:
        subs = self._subscriptions
        return {
            "received": sum(s.received for s in subs),
            "dropped": sum(s.dropped for s in subs),
            "rejected": sum(s.rejected for s in subs),
            "query_errors": self.query_errors,
        }


class _BufferPool:
    """Payload buffers by size, recycled once Zenoh has copied them away (any thread).

    Writing a 1.5 MB frame into fresh pages costs page faults that take longer than the copy.
    """

    def __init__(self, per_size: int = 4) -> None:
        self._free: dict[int, list[bytearray]] = {}
        self._lock = threading.Lock()
        self._per_size = per_size

    def take(self, size: int) -> bytearray:
        with self._lock:
            free = self._free.get(size)
            if free:
                return free.pop()
        return bytearray(size)

    def give_back(self, buffer: bytearray) -> None:
        with self._lock:
            if len(self._free) > 16:
                self._free.clear()  # payload sizes changed: forget the old ones
            free = self._free.setdefault(len(buffer), [])
            if len(free) < self._per_size:
                free.append(buffer)


class ZenohBus:
    """The bus over a real Zenoh session (client of a router by default)."""

    def __init__(self, session: Any, *, cell: str = "c1") -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = session
        self.cell = cell
        self._publishers: dict[str, Any] = {}
        self._encodings: dict[str, Any] = {}
        self._served = _Served()
        self._counters = _Counters()
        self._pool = _BufferPool()

    @classmethod
    def open(cls, settings: BusSettings | None = None) -> ZenohBus:
        """Open a session as ``settings`` say (default: client of the local router)."""
        import zenoh

        settings = settings or BusSettings()
        try:
            session = zenoh.open(zenoh_config(settings))
        except TelepickError:
            raise
        except Exception as error:
            raise BusError(f"cannot open a Zenoh session to {settings.connect}: {error}") from error
        return cls(session, cell=settings.cell)

    # -- publish ---------------------------------------------------------------------------
    def _encoding(self, name: str) -> Any:
        enc = self._encodings.get(name)
        if enc is None:
            enc = self._encodings[name] = self._zenoh.Encoding(name)
        return enc

    def _publisher(self, key: str, qos: Qos) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            z = self._zenoh
            pub = self._publishers[key] = self.session.declare_publisher(
                key,
                congestion_control=z.CongestionControl.BLOCK if qos.block_when_congested else z.CongestionControl.DROP,
                priority=getattr(z.Priority, qos.priority),
                express=qos.express,
            )
        return pub

    def publish(self, key: str, message: Message, *, qos: Qos | None = None) -> None:
        """Publish a message; blocks briefly under congestion on streams that must not drop."""
        self.publish_raw(key, encode(message, allocate=self._pool.take), encoding=encoding_for(message), qos=qos)

    def publish_raw(
        self, key: str, payload: bytes | bytearray, *, encoding: str = RAW_ENCODING, qos: Qos | None = None
    ) -> None:
        """Publish bytes as they are, with an encoding string (replay, bridges).

        A bytearray payload is recycled for later encodes: the put has copied it into Zenoh's
        buffers by the time it returns.
        """
        self._publisher(key, qos or qos_for_key(key)).put(payload, encoding=self._encoding(encoding))
        if isinstance(payload, bytearray):
            self._pool.give_back(payload)

    def publish_raw_prepare(self, key: str, *, qos: Qos | None = None) -> None:
        """Declare the publisher of ``key`` now, so that its first put is not the slow one."""
        self._publisher(key, qos or qos_for_key(key))

    def wait_for_matching(self, keys: Iterable[str], *, timeout_s: float) -> bool:
        """Wait until every declared publisher of ``keys`` has a subscriber (True) or time out."""
        deadline = time.monotonic() + timeout_s
        pending = [self._publishers[k] for k in keys if k in self._publishers]
        while pending and time.monotonic() < deadline:
            pending = [p for p in pending if not p.matching_status.matching]
            if pending:
                time.sleep(0.01)
        return not pending

    # -- subscribe -------------------------------------------------------------------------
    def _declare(self, key: str, qos: Qos, convert: Callable[[Any], T]) -> Subscription[T]:
        holder: list[Any] = []
        sub: Subscription[T] = Subscription(key, qos, convert, on_close=lambda: holder and holder[0].undeclare())

        def on_sample(sample: Any) -> None:
            sub.push_threadsafe(
                RawSample(str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns())
            )

        holder.append(self.session.declare_subscriber(key, on_sample))
        self._counters.track(sub)
        return sub

    def subscribe(self, key: str, model: type[M], *, qos: Qos | None = None) -> Subscription[M]:
        """Messages of ``model`` on ``key`` (may hold wildcards)."""
        return self._declare(key, qos or qos_for_key(key), _decoder(model))

    def subscribe_raw(self, key: str, *, qos: Qos | None = None) -> Subscription[RawSample]:
        return self._declare(key, qos or qos_for_key(key), lambda raw: raw)

    # -- queries ---------------------------------------------------------------------------
    def query(
        self, selector: str, model: type[M], *, payload: Message | None = None, timeout_s: float = 5.0
    ) -> Subscription[M]:
        """Replies to a query, as they come; the iteration ends when the query is done.

        An error reply raises :class:`QueryError` from the iteration.
        """
        z = self._zenoh
        sub: Subscription[M] = Subscription(selector, EVENT, self._reply_converter(model))

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                s = reply.ok
                sub.push_threadsafe(RawSample(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.time_ns()))
            else:
                sub.push_threadsafe(QueryError(f"{selector}: {reply.err.payload.to_string()}"))

        # No consolidation: a served handler may stream several replies (progress) on one key.
        kwargs: dict[str, Any] = {"timeout": timeout_s, "target": z.QueryTarget.ALL, "consolidation": z.ConsolidationMode.NONE}
        if payload is not None:
            kwargs["payload"] = encode(payload)
            kwargs["encoding"] = self._encoding(encoding_for(payload))
        try:
            self.session.get(selector, z.handlers.Callback(on_reply, sub.end), **kwargs)
        except Exception as error:
            raise QueryError(f"query {selector} failed: {error}") from error
        return sub

    def _reply_converter(self, model: type[M]) -> Callable[[Any], M]:
        decode_sample = _decoder(model)

        def convert(item: Any) -> M:
            if isinstance(item, QueryError):
                self._counters.query_errors += 1
                raise item
            return decode_sample(item)

        return convert

    def serve(self, key: str, handler: Handler) -> Token:
        """Answer queries on ``key`` with ``handler`` (one or several replies, or an error)."""
        loop = asyncio.get_running_loop()

        def on_query(query: Any) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            encoding = str(query.encoding) if query.encoding is not None else None
            params = dict(query.parameters.items()) if hasattr(query.parameters, "items") else {}
            request = Request(str(query.key_expr), params, payload, encoding)
            loop.call_soon_threadsafe(self._served.spawn, self._answer(key, query, handler, request))

        return self.session.declare_queryable(key, on_query)

    async def _answer(self, key: str, query: Any, handler: Handler, request: Request) -> None:
        try:
            async for reply in _Served.replies(handler, request):
                reply_key, message = _reply_key(key, request.key, reply)
                query.reply(reply_key, encode(message), encoding=self._encoding(encoding_for(message)))
        except TelepickError as error:
            log.warning("refused query on %s: %s", request.key, error)
            query.reply_err(str(error))
        except Exception as error:
            log.exception("query handler for %s failed", request.key)
            query.reply_err(f"internal error: {type(error).__name__}: {error}")
        finally:
            query.drop()

    # -- liveliness ------------------------------------------------------------------------
    def declare_token(self, key: str) -> Token:
        return self.session.liveliness().declare_token(key)

    def watch_liveliness(self, key: str) -> Subscription[LivelinessChange]:
        z = self._zenoh
        holder: list[Any] = []
        sub: Subscription[LivelinessChange] = Subscription(
            key, EVENT, lambda c: c, on_close=lambda: holder and holder[0].undeclare()
        )

        alive: set[str] = set()
        lock = threading.Lock()

        def on_change(sample: Any) -> None:
            # The history and the live declaration can both report one token: pass on changes only.
            key, is_alive = str(sample.key_expr), sample.kind == z.SampleKind.PUT
            with lock:
                if is_alive == (key in alive):
                    return
                (alive.add if is_alive else alive.discard)(key)
            sub.push_threadsafe(LivelinessChange(key, is_alive))

        holder.append(self.session.liveliness().declare_subscriber(key, on_change, history=True))
        return sub

    async def alive(self, key: str, *, timeout_s: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens that match ``key`` now."""

        def ask() -> list[str]:
            found = []
            for reply in self.session.liveliness().get(key, timeout=timeout_s):
                if reply.ok is not None:
                    found.append(str(reply.ok.key_expr))
            return sorted(set(found))

        return await asyncio.to_thread(ask)

    def counters(self) -> dict[str, int]:
        return self._counters.snapshot()

    async def close(self) -> None:
        await asyncio.to_thread(self.close_now)

    def close_now(self) -> None:
        """Undeclare everything and close the session (blocking)."""
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
        self.session.close()


def _intersects(a: str, b: str) -> bool:
    import zenoh

    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


class _LocalToken:
    def __init__(self, release: Callable[[], None]) -> None:
        self._release: Callable[[], None] | None = release

    def undeclare(self) -> None:
        if self._release:
            self._release()
            self._release = None


@dataclass
class _LocalState:
    subscriptions: list[tuple[str, Subscription[Any]]] = field(default_factory=list)
    queryables: list[tuple[str, Handler]] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    watchers: list[tuple[str, Subscription[LivelinessChange]]] = field(default_factory=list)


class InMemoryBus:
    """The bus inside one process: same interface and codec, no network.

    Payloads still go through msgpack, so a unit test on this bus checks what would travel.
    """

    def __init__(self, *, cell: str = "c1") -> None:
        self.cell = cell
        self._state = _LocalState()
        self._served = _Served()
        self._counters = _Counters()

    def publish(self, key: str, message: Message, *, qos: Qos | None = None) -> None:
        self.publish_raw(key, encode(message), encoding=encoding_for(message), qos=qos)

    def publish_raw(self, key: str, payload: bytes, *, encoding: str = RAW_ENCODING, qos: Qos | None = None) -> None:
        raw = RawSample(key, bytes(payload), encoding, time.time_ns())
        for pattern, sub in list(self._state.subscriptions):
            if _intersects(pattern, key):
                sub.push(raw)

    def _declare(self, key: str, qos: Qos, convert: Callable[[Any], T]) -> Subscription[T]:
        entry: list[tuple[str, Subscription[Any]]] = []
        sub: Subscription[T] = Subscription(key, qos, convert, on_close=lambda: self._drop(self._state.subscriptions, entry))
        entry.append((key, sub))
        self._state.subscriptions.append(entry[0])
        self._counters.track(sub)
        return sub

    @staticmethod
    def _drop(items: list[Any], entry: Iterable[Any]) -> None:
        for e in entry:
            if e in items:
                items.remove(e)

    def subscribe(self, key: str, model: type[M], *, qos: Qos | None = None) -> Subscription[M]:
        return self._declare(key, qos or qos_for_key(key), _decoder(model))

    def subscribe_raw(self, key: str, *, qos: Qos | None = None) -> Subscription[RawSample]:
        return self._declare(key, qos or qos_for_key(key), lambda raw: raw)

    def query(
        self, selector: str, model: type[M], *, payload: Message | None = None, timeout_s: float = 5.0
    ) -> Subscription[M]:
        def convert(item: Any) -> M:
            if isinstance(item, QueryError):
                self._counters.query_errors += 1
                raise item
            return decode(item.payload, model, encoding=item.encoding)

        sub: Subscription[M] = Subscription(selector, EVENT, convert)
        key, _, params = selector.partition("?")
        request = Request(
            key,
            dict(p.split("=", 1) if "=" in p else (p, "") for p in params.split(";") if p),
            encode(payload) if payload is not None else None,
            encoding_for(payload) if payload is not None else None,
        )
        handlers = [(k, h) for k, h in self._state.queryables if _intersects(k, key)]

        async def run() -> None:
            try:
                await asyncio.wait_for(asyncio.gather(*(self._answer(k, h, request, sub) for k, h in handlers)), timeout_s)
            except TimeoutError:
                pass
            finally:
                sub._end()

        self._served.spawn(run())
        return sub

    async def _answer(self, key: str, handler: Handler, request: Request, sub: Subscription[Any]) -> None:
        try:
            async for reply in _Served.replies(handler, request):
                reply_key, message = _reply_key(key, request.key, reply)
                sub.push(RawSample(reply_key, encode(message), encoding_for(message), time.time_ns()))
        except TelepickError as error:
            log.warning("refused query on %s: %s", request.key, error)
            sub.push(QueryError(f"{request.key}: {error}"))
        except Exception as error:
            log.exception("query handler for %s failed", request.key)
            sub.push(QueryError(f"{request.key}: internal error: {type(error).__name__}: {error}"))

    def serve(self, key: str, handler: Handler) -> Token:
        entry = (key, handler)
        self._state.queryables.append(entry)
        return _LocalToken(lambda: self._drop(self._state.queryables, [entry]))

    def declare_token(self, key: str) -> Token:
        self._state.tokens.append(key)
        self._notify(key, True)

        def release() -> None:
            self._state.tokens.remove(key)
            self._notify(key, False)

        return _LocalToken(release)

    def _notify(self, key: str, alive: bool) -> None:
        for pattern, sub in self._state.watchers:
            if _intersects(pattern, key):
                sub.push(LivelinessChange(key, alive))

    def watch_liveliness(self, key: str) -> Subscription[LivelinessChange]:
        entry: list[Any] = []
        sub: Subscription[LivelinessChange] = Subscription(
            key, EVENT, lambda c: c, on_close=lambda: self._drop(self._state.watchers, entry)
        )
        entry.append((key, sub))
        self._state.watchers.append(entry[0])
        for token in self._state.tokens:
            if _intersects(key, token):
                sub.push(LivelinessChange(token, True))
        return sub

    async def alive(self, key: str, *, timeout_s: float = 2.0) -> list[str]:
        return sorted(t for t in self._state.tokens if _intersects(key, t))

    def counters(self) -> dict[str, int]:
        return self._counters.snapshot()

    async def close(self) -> None:
        for _, sub in list(self._state.subscriptions):
            sub.close()


def open_bus(settings: BusSettings | None = None) -> ZenohBus:
    """Open the Zenoh bus (the usual entry point of a service or a command)."""
    return ZenohBus.open(settings)
