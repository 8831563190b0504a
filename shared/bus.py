"""The bus: typed publish/subscribe, queries and liveliness over Zenoh, for asyncio.

zenoh-python's API is callbacks and channels (its asyncio API was dropped upstream), so this is
the one place that bridges to asyncio. A subscriber's callback runs in the Python thread that
zenoh-python gives it and pushes each sample into a bounded :class:`Subscription` queue, which
applies the policy of the stream's :mod:`~telepick.qos` class right there (sensor streams keep
the newest, commands keep all) and wakes the event loop (``call_soon_threadsafe``) only when a
consumer is waiting for it. Decoding and validation happen when the consumer takes an item, in
the loop; a large payload queued behind others stays in Zenoh's buffer until then, so a frame
that a keep-newest queue pushes out is never even copied.

Large payloads are put from a Zenoh shared-memory pool of the process (:class:`_SharedMemory`):
one copy into pages that stay mapped, where a plain put copies into fresh pages and then again
into Zenoh's own shared memory. Where a typed 1.5 MB frame still spends more than raw bytes do
(``telepick bench bus``): encoding copies the arrays into one payload buffer first; decode and
validation; one wake-up of the loop per hop; and in a process that also publishes frames from
its loop, the copy out of Zenoh in the receive thread lands in freshly faulted pages (375 page
faults, ~0.5 ms, on this machine; glibc's trim and mmap thresholds do not change it).
Run between megabyte copies, with cold caches, the Python steps take 3-4x what a
micro-benchmark says.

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
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine, Iterable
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


_EMPTY: Any = object()
_END: Any = object()


def _expire(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_exception(TimeoutError())


class Subscription(Generic[T]):
    """A bounded receive queue fed from any thread, read with ``async for`` in the event loop.

    Producers (a Zenoh thread, or the loop itself) call :meth:`push`, which applies the queue
    policy on the spot, so the queue stays bounded however busy the consumer is. The loop is
    woken only when a consumer is actually waiting, once per batch: a busy consumer finds what
    arrived meanwhile on its next read without a wake-up of its own. Items are converted
    (decode, validation) only when the consumer takes them, so an item pushed out of a full
    keep-newest queue is never decoded.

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
        self._keep_newest = qos.queue is QueuePolicy.KEEP_NEWEST
        self._depth = qos.depth
        self._convert = convert
        self._on_close = on_close
        self._items: deque[Any] = deque()
        # Guards the queue, the flags and the waiters: push() runs in other threads.
        self._lock = threading.Lock()
        self._waiters: list[asyncio.Future[None]] = []
        self._wake_pending = False
        self._lost_unlogged = 0  # keep-all overflows, logged by the consumer (not in Zenoh's thread)
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._ended = False  # no more items will come; iteration stops once the queue is empty
        self._closed = False  # the consumer closed it: nothing more is kept

    @property
    def idle(self) -> bool:
        """Nothing is queued: the consumer keeps up (a hint; any thread may read it)."""
        return not self._items

    @property
    def done(self) -> bool:
        """Closed, or ended (a finished query): no further items will be queued."""
        return self._closed or self._ended

    def push(self, item: Any) -> None:
        """Queue an item (any thread), with the stream's policy when the queue is full."""
        with self._lock:
            if self._closed or self._ended:
                return
            self.received += 1
            if len(self._items) >= self._depth:
                self.dropped += 1
                if not self._keep_newest:
                    self._lost_unlogged += 1
                    return
                self._items.popleft()
            self._items.append(item)
            if not self._waiters or self._wake_pending:
                return
            self._wake_pending = True
        self._schedule_wake()

    def _schedule_wake(self) -> None:
        if threading.get_ident() == self._loop_thread:
            self._wake()
        else:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                self._loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
            waiters, self._waiters = self._waiters, []
        for waiter in waiters:
            if not waiter.done():
                waiter.set_result(None)

    def end(self) -> None:
        """No more items will come (any thread); iteration stops once the queue is empty."""
        with self._lock:
            self._ended = True
            if not self._waiters or self._wake_pending:
                return
            self._wake_pending = True
        self._schedule_wake()

    def close(self) -> None:
        """Stop receiving (undeclares the underlying subscriber)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._items.clear()
            self._wake_pending = True
        self._schedule_wake()
        if self._on_close:
            self._on_close()

    def __aiter__(self) -> Subscription[T]:
        return self

    async def __anext__(self, deadline: float | None = None) -> T:
        """The next converted item; waits (until ``deadline``, loop time) only if none is queued.

        The wait is one future that push() resolves, with a timer for the deadline: no task per
        call (asyncio.wait_for would wrap each call in a task of its own).
        """
        while True:
            with self._lock:
                if self._items:
                    item = self._items.popleft()
                elif self._ended or self._closed:
                    item = _END
                else:
                    item = _EMPTY
                    waiter = self._loop.create_future()
                    self._waiters.append(waiter)
                lost = self._lost_unlogged
                if lost:
                    self._lost_unlogged = 0
            if lost:
                log.error("receive queue of %s is full (%d): %d sample(s) lost", self.key, self._depth, lost)
            if item is _END:
                raise StopAsyncIteration
            if item is _EMPTY:
                await self._wait(waiter, deadline)
                continue
            try:
                return self._convert(item)
            except DecodeError as error:
                self.rejected += 1
                log.warning("dropped a payload on %s: %s", getattr(item, "key", self.key), error)

    def next(self, timeout_s: float | None = None) -> Coroutine[Any, Any, T]:
        """The next item (await it), or TimeoutError once ``timeout_s`` has passed."""
        return self.__anext__(None if timeout_s is None else self._loop.time() + timeout_s)

    async def _wait(self, waiter: asyncio.Future[None], deadline: float | None) -> None:
        timer = None
        try:
            if deadline is not None:
                if deadline <= self._loop.time():
                    raise TimeoutError
                timer = self._loop.call_at(deadline, _expire, waiter)
            await waiter
        finally:
            if timer is not None:
                timer.cancel()
            with self._lock:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)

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
        self._subscriptions = [s for s in self._subscriptions if not s.done]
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


# Payloads smaller than this are always copied out in Zenoh's callback: cheap, and it frees the
# Zenoh receive batch they point into. Larger ones, which Zenoh reassembles into a buffer of their
# own, are copied out there only while the consumer keeps up (see _PendingSample).
_COPY_AT_ONCE = 64 * 1024


class _PendingSample:
    """A large Zenoh sample queued behind others, its payload still in Zenoh's buffer.

    With nothing queued the callback copies a payload out at once: the consumer will take it
    next, and the copy then overlaps whatever the consumer is doing (a blocking put, say), which
    is what keeps a round trip short. Behind a backlog the copy waits for the consumer, in its
    own thread: a frame pushed out of a full keep-newest queue is then never copied at all.
    (A payload that came through shared memory, as on one host it does, holds its buffer in the
    sender's pool until it is taken: the queue's depth bounds how many.)
    """

    __slots__ = ("received_nanos", "sample")

    def __init__(self, sample: Any, received_nanos: int) -> None:
        self.sample = sample
        self.received_nanos = received_nanos

    @property
    def key(self) -> str:
        return str(self.sample.key_expr)

    def raw(self) -> RawSample:
        s = self.sample
        return RawSample(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), self.received_nanos)


def _raw_sample(item: RawSample | _PendingSample) -> RawSample:
    return item if isinstance(item, RawSample) else item.raw()


class _SharedMemory:
    """Large payloads put from a Zenoh shared-memory provider of this process.

    A plain put copies the payload into a ``ZBytes`` (fresh pages, faulted in on every frame)
    and Zenoh copies that again into its own shared memory for a receiver on this host. Written
    straight into the provider's buffer it is copied once, into pages that stay mapped; a
    receiver on the same host maps the buffer, a remote one gets it over the network as before.
    When the pool is full (receivers still hold earlier buffers) or cannot be made (no
    /dev/shm), a put takes the plain path: a slow receiver never blocks a sender here.
    """

    MIN_BYTES = 64 * 1024  # below this a plain put is as cheap

    def __init__(self, pool_bytes: int) -> None:
        self.pool_bytes = pool_bytes
        self.sent = 0  # payloads put from shared memory
        self.fallbacks = 0  # large payloads put the plain way (pool full, or too large for it)
        self._provider: Any = None
        self._policy: Any = None
        self._lock = threading.Lock()
        self._broken = pool_bytes == 0

    def _open(self) -> Any:
        with self._lock:
            if self._provider is None and not self._broken:
                try:
                    from zenoh import shm

                    self._provider = shm.ShmProvider.default_backend(self.pool_bytes)
                    self._policy = shm.GarbageCollect()  # reclaim released buffers, never wait
                except Exception as error:  # no shared memory here: every put stays plain
                    self._broken = True
                    log.warning("no Zenoh shared memory (%s): large payloads go the plain way", error)
            return self._provider

    def wrap(self, payload: bytes | bytearray) -> Any | None:
        """A shared-memory copy of ``payload`` to put instead of it, or None for a plain put."""
        size = len(payload)
        if size < self.MIN_BYTES or self._broken or not isinstance(payload, bytes | bytearray):
            return None
        provider = self._provider or self._open()
        if provider is None:
            return None
        try:
            buffer = provider.alloc(size, self._policy)
        except Exception:  # the pool is full, or smaller than the payload
            self.fallbacks += 1
            return None
        buffer[0:size] = payload
        self.sent += 1
        return buffer


class ZenohBus:
    """The bus over a real Zenoh session (client of a router by default)."""

    def __init__(self, session: Any, *, cell: str = "c1", shared_memory_bytes: int = 0) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = session
        self.cell = cell
        self._publishers: dict[str, Any] = {}
        self._encodings: dict[str, Any] = {}
        self._served = _Served()
        self._counters = _Counters()
        self._pool = _BufferPool()
        self.shared_memory = _SharedMemory(shared_memory_bytes)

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
        return cls(session, cell=settings.cell, shared_memory_bytes=settings.shared_memory_mb << 20)

    # -- publish ---------------------------------------------------------------------------
    def _encoding(self, name: str) -> Any:
        enc = self._encodings.get(name)
        if enc is None:
            enc = self._encodings[name] = self._zenoh.Encoding(name)
        return enc

    def _publisher(self, key: str, qos: Qos | None) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            z = self._zenoh
            qos = qos or qos_for_key(key)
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

        A large payload goes out from shared memory (see :class:`_SharedMemory`). A bytearray
        payload is recycled for later encodes: the put has copied it away by the time it returns.
        The publisher of a key is declared on its first use, with ``qos`` or the stream's QoS.
        """
        shared = self.shared_memory.wrap(payload)
        self._publisher(key, qos).put(payload if shared is None else shared, encoding=self._encoding(encoding))
        if isinstance(payload, bytearray):
            self._pool.give_back(payload)

    def publish_raw_prepare(self, key: str, *, qos: Qos | None = None) -> None:
        """Declare the publisher of ``key`` now, so that its first put is not the slow one."""
        self._publisher(key, qos)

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
    def _declare(self, key: str, qos: Qos, convert: Callable[[RawSample], T]) -> Subscription[T]:
        holder: list[Any] = []
        sub: Subscription[T] = Subscription(
            key, qos, lambda item: convert(_raw_sample(item)), on_close=lambda: holder and holder[0].undeclare()
        )
        push, now = sub.push, time.time_ns

        # Runs in the Python thread that zenoh-python starts for each callback subscriber. (A
        # callback on Zenoh's own network thread, indirect=False, would create and destroy a
        # Python thread state per sample: measured at 3x the CPU of this for small messages,
        # and it would stall the session's network thread whenever the loop holds the GIL.)
        def on_sample(sample: Any) -> None:
            payload = sample.payload
            if len(payload) < _COPY_AT_ONCE or sub.idle:
                push(RawSample(str(sample.key_expr), payload.to_bytes(), str(sample.encoding), now()))
            else:
                push(_PendingSample(sample, now()))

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
                sub.push(RawSample(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.time_ns()))
            else:
                sub.push(QueryError(f"{selector}: {reply.err.payload.to_string()}"))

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
            sub.push(LivelinessChange(key, is_alive))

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
                sub.end()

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
