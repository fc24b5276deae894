"""The policy server: a saved policy over websockets, several clients batched together.

:class:`PolicyServer` loads a saved policy (:func:`~sureflow_rl.training.load_policy`) and answers
``infer`` requests (docs/serve.md, "Protocol"). Requests that arrive within ``batch_window_ms``
of the first one waiting run as one batch through the actor, up to ``max_batch`` rows; the window
closes early once every open connection has a request waiting (each connection has at most one in
flight), so a lone client never waits for it. Every row draws its own noise from the request's
``noise_seed`` / ``noise_index`` (:mod:`~sureflow_rl.serve.noise`): a reply depends on its
request only, never on who else is connected.

The event loop only decodes, checks and routes messages; the actor runs in one worker thread, so
that the loop keeps reading, answering bad requests and timing out idle clients while a batch
computes. A request that fails its checks gets an error reply naming the entry and the form it
must have (:class:`~sureflow_rl.serve.schema.RequestError`); a batch whose forward raises is
re-run one request at a time, so one bad row costs the others nothing but time. A client that
disconnects while its request waits has its rows dropped before the batch runs.

Security: the server listens on ``127.0.0.1`` unless told otherwise. A non-loopback ``host``
needs an API token, which clients send as ``Authorization: Bearer <token>`` in the websocket
handshake and which is compared with :func:`hmac.compare_digest`; a missing or wrong token gets
HTTP 401 before any message is read. Messages are msgpack (:mod:`~sureflow_rl.serve.wire`, never
pickle) of at most ``max_message_bytes`` (a larger one closes the connection with code 1009), a
connection without a request for ``idle_timeout`` seconds is closed, and a client that does not
read its reply within ``send_timeout`` seconds is dropped. The traffic is not encrypted: beyond
one machine, put a TLS proxy in front.

Examples:
    >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
    >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", cameras=(), use_language=False))
    >>> PolicyServer(actor, host="0.0.0.0")
    Traceback (most recent call last):
    ...
    ValueError: PolicyServer: host='0.0.0.0' is not a loopback address: serving beyond this \
machine needs an API token (token=... / --token / SUREFLOW_SERVE_TOKEN).
    >>> with PolicyServer(actor, port=0).start() as server:  # doctest: +SKIP
    ...     print(server.url)
    ws://127.0.0.1:40123
"""
from __future__ import annotations

import asyncio
import hmac
import ipaddress
import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

import torch
from tensordict import TensorDict

from .noise import RowNoise
from .schema import PolicySchema, Request, RequestError, request_id
from .wire import WireError, pack, require, unpack

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "TOKEN_ENV", "PolicyServer", "is_loopback"]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: The environment variable the command line reads the API token from (``--token`` overrides):
#: a token on the command line is visible to every user of the machine in the process list.
TOKEN_ENV = "SUREFLOW_SERVE_TOKEN"
# websockets' per-connection queue of received messages: a client that floods requests stops
# being read (TCP backpressure) instead of buffering max_queue * max_message_bytes
_MAX_QUEUE = 2


def is_loopback(host: str | None) -> bool:
    """Whether ``host`` only listens on this machine (``localhost`` or a loopback address).

    Examples:
        >>> is_loopback("127.0.0.1"), is_loopback("::1"), is_loopback("0.0.0.0"), is_loopback("")
        (True, True, False, False)
    """
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host or "").is_loopback
    except ValueError:  # a host name other than localhost, or "" (every interface)
        return False


@dataclass
class _Pending:
    request: Request
    future: asyncio.Future


def _error(code: str, message: str, key: str | None = None, expected: str | None = None,
           rid: Any = None) -> dict[str, Any]:
    return {"type": "error", "id": rid, "code": code, "key": key, "expected": expected,
            "message": message}


class PolicyServer:
    """Serves one policy over websockets with dynamic batching (module docstring).

    Args:
        policy: a saved-policy directory (or a run directory holding one) or an actor.

    Keyword Args:
        host: the address to listen on (default ``127.0.0.1``: this machine only).
        port: the port (``0``: any free port; :attr:`port` says which once started).
        token: the API token clients must send; required for a non-loopback ``host``.
        batch_window_ms: how long the first waiting request waits for others to join its batch.
        max_batch: the most rows one forward (and one request) holds.
        max_message_bytes: the largest message accepted.
        idle_timeout: seconds a connection may go without a request.
        send_timeout: seconds a client has to read its reply (and the announce message).
        device: where the actor runs.

    Raises:
        ValueError: a non-loopback ``host`` without ``token``, or a limit out of range.
    """

    def __init__(
        self,
        policy: Any,
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        token: str | None = None,
        batch_window_ms: float = 2.0,
        max_batch: int = 32,
        max_message_bytes: int = 8 * 2**20,
        idle_timeout: float = 120.0,
        send_timeout: float = 10.0,
        device: str | torch.device = "cpu",
    ) -> None:
        self.host, self.port, self.token = host, int(port), token or None
        if not is_loopback(host) and self.token is None:
            raise ValueError(
                f"PolicyServer: host={host!r} is not a loopback address: serving beyond this "
                f"machine needs an API token (token=... / --token / {TOKEN_ENV})."
            )
        checks = {"batch_window_ms": batch_window_ms >= 0, "max_batch": max_batch >= 1,
                  "max_message_bytes": max_message_bytes >= 1024,
                  "idle_timeout": idle_timeout > 0, "send_timeout": send_timeout > 0}
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"PolicyServer: {bad[0]} is out of range (batch_window_ms >= 0, "
                             "max_batch >= 1, max_message_bytes >= 1024, timeouts > 0).")
        self.batch_window = float(batch_window_ms) / 1e3
        self.max_batch = int(max_batch)
        self.max_message_bytes = int(max_message_bytes)
        self.idle_timeout, self.send_timeout = float(idle_timeout), float(send_timeout)
        self.actor = _load_actor(policy, device)
        self.schema = PolicySchema.from_actor(self.actor, max_batch=self.max_batch)
        self._noise = RowNoise(self.actor)
        self._hello = pack(self.schema.hello(
            max_message_bytes=self.max_message_bytes, batch_window_ms=float(batch_window_ms),
            idle_timeout=self.idle_timeout, token_required=self.token is not None,
        ))
        #: counters: ``requests`` / ``rows`` / ``batches`` run, ``errors`` replied, ``dropped``
        #: requests of clients that left before their batch ran.
        self.stats = {"requests": 0, "rows": 0, "batches": 0, "errors": 0, "dropped": 0}
        self._open = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """``ws://host:port`` (the port the server listens on once started)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # ------------------------------------------------------------------ running
    async def serve(self, ready: Callable[[], None] | None = None) -> None:
        """Serves until :meth:`stop` (``ready`` is called once listening)."""
        ws_server = require("websockets.asyncio.server")
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        executor = ThreadPoolExecutor(1, thread_name_prefix="sureflow-serve")
        try:
            async with ws_server.serve(
                self._handle, self.host, self.port, compression=None,
                max_size=self.max_message_bytes, max_queue=_MAX_QUEUE,
                process_request=self._authorize, open_timeout=self.send_timeout,
                close_timeout=self.send_timeout,
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                self._log_start()
                batcher = asyncio.create_task(self._batch_loop(executor))
                if ready is not None:
                    ready()
                try:
                    await self._stop.wait()
                finally:
                    batcher.cancel()
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
            log.info("stopped serving on %s", self.url)

    def run(self) -> None:
        """Serves in this thread until SIGINT / SIGTERM: the command line's loop."""
        import signal

        async def main():
            loop = asyncio.get_running_loop()

            def ready():
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.add_signal_handler(sig, self._stop.set)

            await self.serve(ready=ready)

        asyncio.run(main())

    def start(self, timeout: float = 60.0) -> PolicyServer:
        """Serves in a background thread; returns ``self`` once listening.

        Raises:
            RuntimeError: already started.
            OSError: the port cannot be bound (raised here, from the thread).
        """
        if self._thread is not None:
            raise RuntimeError("PolicyServer.start: already started.")
        ready, failures = threading.Event(), []

        def main():
            try:
                asyncio.run(self.serve(ready=ready.set))
            except Exception as err:  # handed to start() or, once serving, logged
                failures.append(err)
                log.exception("PolicyServer stopped on an error")
                ready.set()

        self._thread = threading.Thread(target=main, name="sureflow-serve-loop", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise TimeoutError(f"PolicyServer.start: not listening after {timeout} s.")
        if failures:
            raise failures[0]
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Stops a server started with :meth:`start` (open connections are closed)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _log_start(self) -> None:
        log.info("serving a %s policy on %s (batch window %.1f ms, max batch %d rows, "
                 "max message %d bytes, idle timeout %.0f s)",
                 type(self.actor).__name__, self.url, self.batch_window * 1e3, self.max_batch,
                 self.max_message_bytes, self.idle_timeout)
        if self.token is not None:
            log.info("an API token is required: clients send 'Authorization: Bearer <token>'")
        if not is_loopback(self.host):
            log.warning("listening on %r, not a loopback address: whoever reaches it with the "
                        "token runs the policy, and the traffic is not encrypted (use a TLS "
                        "proxy beyond a trusted network)", self.host)

    # ------------------------------------------------------------------ connections
    def _authorize(self, connection, request):
        """websockets' ``process_request``: HTTP 401 without the right token."""
        if self.token is None:
            return None
        scheme, _, given = request.headers.get("Authorization", "").partition(" ")
        if scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(),
                                                              self.token.encode()):
            return None
        log.warning("refused a connection from %s: missing or wrong API token",
                    connection.remote_address)
        return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API token\n")

    async def _handle(self, ws) -> None:
        closed = require("websockets.exceptions").ConnectionClosed
        peer = ws.remote_address
        self._open += 1
        try:
            await asyncio.wait_for(ws.send(self._hello), self.send_timeout)
            while await self._serve_one(ws):
                pass
        except closed as err:
            log.debug("client %s left (%s)", peer, err)
        except asyncio.TimeoutError:
            log.warning("dropping client %s: it did not read its reply within %.0f s",
                        peer, self.send_timeout)
        finally:
            self._open -= 1

    async def _serve_one(self, ws) -> bool:
        """Answers one request; ``False`` once the connection is done."""
        try:
            data = await asyncio.wait_for(ws.recv(), self.idle_timeout)
        except asyncio.TimeoutError:
            log.info("closing the connection of %s: no request for %.0f s", ws.remote_address,
                     self.idle_timeout)
            await ws.close(1000, "idle timeout")
            return False
        reply = await self._answer(ws, data)
        if reply is None:
            return False
        await asyncio.wait_for(ws.send(pack(reply)), self.send_timeout)
        return True

    async def _answer(self, ws, data) -> dict[str, Any] | None:
        """The reply to one message; ``None`` when the client left before it was computed."""
        rid = None
        try:
            message = unpack(data)
            rid = request_id(message)
            request = self.schema.parse(message)
        except WireError as err:
            return self._refuse(ws, _error("malformed", str(err), rid=rid))
        except RequestError as err:
            return self._refuse(ws, _error(err.code, str(err), err.key, err.expected, rid))
        pending = _Pending(request, self._loop.create_future())
        self._queue.put_nowait(pending)
        left = asyncio.ensure_future(ws.wait_closed())
        try:
            await asyncio.wait({pending.future, left}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            left.cancel()
        if not pending.future.done():
            pending.future.cancel()  # the batch loop skips it
            self.stats["dropped"] += 1
            return None
        return {**pending.future.result(), "id": rid}

    def _refuse(self, ws, reply: dict[str, Any]) -> dict[str, Any]:
        self.stats["errors"] += 1
        log.info("error reply to %s: %s", ws.remote_address, reply["message"])
        return reply

    # ------------------------------------------------------------------ batching
    async def _batch_loop(self, executor: ThreadPoolExecutor) -> None:
        loop = asyncio.get_running_loop()
        carry: _Pending | None = None
        while True:
            first = carry if carry is not None else await self._queue.get()
            batch, carry = await self._collect(first)
            batch = [p for p in batch if not p.future.cancelled()]
            if not batch:
                continue
            try:
                results = await loop.run_in_executor(
                    executor, self._compute, [p.request for p in batch])
            except Exception as err:  # _compute answers per request; this is a bug: say so
                log.exception("the inference thread failed")
                results = [_error("internal", f"inference failed: {err}")] * len(batch)
            for pending, result in zip(batch, results):
                if result["type"] == "error":
                    self.stats["errors"] += 1
                if not pending.future.done():
                    pending.future.set_result(result)

    async def _collect(self, first: _Pending) -> tuple[list[_Pending], _Pending | None]:
        """The requests batched with ``first``, and the one that did not fit (if any)."""
        loop = asyncio.get_running_loop()
        batch, rows = [first], first.request.rows
        deadline = loop.time() + self.batch_window
        while rows < self.max_batch and len(batch) < self._open:
            try:
                item = self._queue.get_nowait()
            except asyncio.QueueEmpty:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    item = await asyncio.wait_for(self._queue.get(), remaining)
                except asyncio.TimeoutError:
                    break
            if rows + item.request.rows > self.max_batch:
                return batch, item
            batch.append(item)
            rows += item.request.rows
        return batch, None

    # ------------------------------------------------------------------ inference thread
    def _compute(self, requests: list[Request]) -> list[dict[str, Any]]:
        """One result per request; requests of one input-dtype signature share a forward."""
        results: list[dict[str, Any] | None] = [None] * len(requests)
        groups: dict[tuple, list[int]] = {}
        for i, request in enumerate(requests):
            groups.setdefault(request.signature, []).append(i)
        with torch.no_grad():  # grad mode is per thread: set it in the inference thread
            for indices in groups.values():
                outs = self._run_group([requests[i] for i in indices])
                for i, out in zip(indices, outs):
                    results[i] = out
        return results

    def _run_group(self, group: list[Request]) -> list[dict[str, Any]]:
        try:
            return self._forward(group)
        except Exception as err:  # answered as an error reply; the server goes on
            if len(group) == 1:
                log.exception("inference failed for one request")
                return [_error("internal", f"inference failed: {type(err).__name__}: {err}")]
            log.warning("a batch of %d requests failed (%s: %s): running them one at a time",
                        len(group), type(err).__name__, err)
            return [self._run_group([request])[0] for request in group]

    def _forward(self, group: list[Request]) -> list[dict[str, Any]]:
        device = self.actor.action_normalizer.loc.device
        rows = sum(r.rows for r in group)
        data: dict[Any, Any] = {key: torch.cat([r.tensors[key] for r in group]).to(device)
                                for key in group[0].tensors}
        if group[0].instructions is not None:
            data[self.actor.tensor_keys.instruction] = [s for r in group for s in r.instructions]
        td = TensorDict(data, batch_size=[rows])
        z, z_refine = self._noise.draw([row for r in group for row in r.noise])
        kwargs = {} if z_refine is None else {"refine_noise": z_refine}
        out = self.actor(td, noise=z, **kwargs)
        names = self.schema.outputs
        chunk = out.get(names["action_chunk"]).float().cpu().numpy()
        action = out.get(names["action"]).float().cpu().numpy()
        stats = {n: out.get(k).float().cpu().numpy() for n, k in names["refinement"].items()}
        self.stats["batches"] += 1
        self.stats["rows"] += rows
        self.stats["requests"] += len(group)
        results, start = [], 0
        for r in group:
            part = slice(start, start + r.rows) if not r.single else start
            start += r.rows
            results.append({"type": "result", "action_chunk": chunk[part], "action": action[part],
                            "refinement": {n: v[part] for n, v in stats.items()},
                            "batch_rows": rows})
        return results


def _load_actor(policy: Any, device: str | torch.device):
    """The actor to serve, in eval mode: a saved-policy path is loaded."""
    if isinstance(policy, (str, os.PathLike)):
        from sureflow_rl.training.saved_policy import load_policy

        return load_policy(policy, device=device)
    from sureflow_rl.modules.actor import SUREFlowActor

    if not isinstance(policy, SUREFlowActor):
        raise TypeError(f"PolicyServer: expected a saved-policy directory or a SUREFlowActor, "
                        f"got {type(policy).__name__}.")
    return policy.to(device).eval()
