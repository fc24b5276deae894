"""Clients of a policy server: :class:`PolicyClient` (numpy in, numpy out) and
:class:`RemotePolicy`, a TorchRL policy module over it.

:class:`PolicyClient` is a blocking client (websockets' sync client) for a robot's control loop:
it reads the announce message on connect (:attr:`PolicyClient.announce`) and sends one
observation, or a batch of rows, per :meth:`PolicyClient.infer`.

:class:`RemotePolicy` stands where a :class:`~sureflow_rl.modules.SUREFlowActor` would: the same
``in_keys`` / ``out_keys`` (as the server announces them), the same outputs (the chunk, its first
action, the ``refinement`` statistics), and the actor's per-row noise protocol: after
``seed_noise(seeds)`` row ``i`` draws its chunks from the stream seeded ``seeds[i]``, the row of
each input named by its ``noise_row`` entry; the module counts the chunks every row has drawn and
sends ``noise_seed`` / ``noise_index`` with each request, so the server draws what the in-process
actor would (:mod:`~sureflow_rl.serve.noise`). ``env.rollout(policy=...)``,
``MultiStepActorWrapper`` and :func:`~sureflow_rl.evaluation.evaluate` use it as they use the
actor. It connects on first use and pickles without its connection (a copy in another process
connects there).

Examples:
    >>> policy = RemotePolicy("ws://127.0.0.1:8765")  # no connection yet
    >>> import pickle
    >>> pickle.loads(pickle.dumps(policy)).url
    'ws://127.0.0.1:8765'
    >>> from torchrl.modules import MultiStepActorWrapper  # doctest: +SKIP
    >>> rollout = env.rollout(100, MultiStepActorWrapper(policy, n_steps=policy.config.chunk))
    ... # doctest: +SKIP
"""
from __future__ import annotations

import itertools
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.nn.probabilistic import InteractionType, interaction_type
from torchrl.data import Composite, Unbounded

from sureflow_rl.modules.actor import noise_rows

from .noise import NOISE_MODES
from .wire import (
    PROTOCOL,
    PROTOCOL_VERSION,
    ServeError,
    key_from_wire,
    pack,
    require,
    unpack,
)

__all__ = ["PolicyClient", "RemotePolicy"]

log = logging.getLogger(__name__)

# replies are small (a chunk per row); the announce message holds the instruction table
_MAX_REPLY_BYTES = 64 * 2**20
_DETERMINISTIC = (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN)


def _to_wire(value: Any) -> Any:
    """An observation value as it travels: tensors as numpy arrays, nested maps for tuple keys."""
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for key, item in value.items():
            parts = key if isinstance(key, tuple) else (key,)
            node = out
            for part in parts[:-1]:
                node = node.setdefault(part, {})
            node[parts[-1]] = _to_wire(item)
        return out
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, (NonTensorData, NonTensorStack)):
        return value.tolist()
    return value


class PolicyClient:
    """A blocking client of a :class:`~sureflow_rl.serve.PolicyServer`.

    Args:
        url: ``ws://host:port``.
        token: the server's API token (sent as ``Authorization: Bearer <token>``).

    Keyword Args:
        timeout: seconds to wait for a reply (the connection is closed after a timeout: a late
            reply would otherwise answer the next request).
        open_timeout: seconds to wait for the connection and the announce message.

    Raises:
        PermissionError: the server refused the token (HTTP 401).
        ConnectionError: the server cannot be reached, or does not speak this protocol version.

    Examples:
        >>> with PolicyClient("ws://127.0.0.1:8765") as client:  # doctest: +SKIP
        ...     reply = client.infer({"observation": {"state": state, "image": image}},
        ...                          noise_seed=0)
        >>> reply["action_chunk"].shape  # doctest: +SKIP
        (10, 7)
    """

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 30.0,
                 open_timeout: float = 10.0) -> None:
        sync_client = require("websockets.sync.client")
        exceptions = require("websockets.exceptions")
        self.url, self.timeout = url, float(timeout)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            # proxy=None: a loopback or LAN server is never reached through an HTTP(S)_PROXY
            self._ws = sync_client.connect(
                url, additional_headers=headers, compression=None, max_size=_MAX_REPLY_BYTES,
                open_timeout=open_timeout, proxy=None)
        except exceptions.InvalidStatus as err:
            status = err.response.status_code
            if status == 401:
                raise PermissionError(f"{url} refused the connection: missing or wrong API "
                                      "token (HTTP 401).") from err
            raise ConnectionError(f"{url} refused the connection: HTTP {status}.") from err
        except (OSError, exceptions.InvalidHandshake, TimeoutError) as err:
            raise ConnectionError(f"cannot connect to {url}: {type(err).__name__}: "
                                  f"{err}") from err
        self._ids = itertools.count()
        self.announce = self._hello(open_timeout)

    def _hello(self, timeout: float) -> dict[str, Any]:
        try:
            hello = unpack(self._ws.recv(timeout=timeout))
        except TimeoutError:
            self.close()
            raise ConnectionError(f"{self.url} sent no announce message within {timeout} s: "
                                  f"not a {PROTOCOL} server?") from None
        if not isinstance(hello, dict) or hello.get("protocol") != PROTOCOL:
            self.close()
            raise ConnectionError(f"{self.url} is not a {PROTOCOL} server.")
        if hello.get("version") != PROTOCOL_VERSION:
            self.close()
            raise ConnectionError(
                f"{self.url} speaks {PROTOCOL} version {hello.get('version')}; this client "
                f"speaks version {PROTOCOL_VERSION}: install the same sureflow_rl on both ends."
            )
        return hello

    @property
    def closed(self) -> bool:
        """Whether the connection is closed (by either end)."""
        return self._ws.state.name in ("CLOSING", "CLOSED")

    def infer(
        self,
        observation: Mapping[str, Any],
        *,
        noise_seed: int | Sequence[int] | None = None,
        noise_index: int | Sequence[int] | None = None,
        noise: str = "random",
    ) -> dict[str, Any]:
        """The action chunk for one observation (or a batch of rows).

        Args:
            observation: the announced inputs, as nested maps (``{"observation": {"image": ...,
                "state": ...}, "language_instruction": "..."}``) or tuple keys; numpy arrays or
                tensors; ``[*shape]`` for one observation, ``[B, *shape]`` for ``B`` rows.

        Keyword Args:
            noise_seed: per-row seeds of the initial noise (an int for one observation).
            noise_index: per-row chunks already drawn from those seeds' streams (default 0).
            noise: ``"random"`` or ``"deterministic"`` (``z = 0``).

        Returns:
            ``{"action_chunk": [B?, H, A], "action": [B?, A], "refinement": {stat: [B?]},
            "batch_rows": rows of the forward that served it}`` (numpy; no ``B`` for one
            observation).

        Raises:
            ServeError: the server's error reply (``code``, ``key``, ``expected``).
            ValueError: the message exceeds the server's ``max_message_bytes``, or ``noise`` is
                not a noise mode.
            TimeoutError: no reply within ``timeout`` (the connection is then closed).
        """
        if noise not in NOISE_MODES:
            raise ValueError(f"noise={noise!r}; valid: {list(NOISE_MODES)}.")
        message: dict[str, Any] = {"type": "infer", "version": PROTOCOL_VERSION,
                                   "inputs": _to_wire(observation), "noise": noise}
        if noise_seed is not None:
            message["noise_seed"] = noise_seed
        if noise_index is not None:
            message["noise_index"] = noise_index
        return self.request(message)

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Sends one message (an ``id`` is added) and returns its reply.

        Raises:
            ServeError: an error reply.
            ValueError: the message exceeds the server's ``max_message_bytes``.
            TimeoutError: no reply within ``timeout``.
        """
        rid = next(self._ids)
        data = pack({**message, "id": rid})
        limit = self.announce.get("max_message_bytes")
        if limit is not None and len(data) > limit:
            raise ValueError(f"the request is {len(data)} bytes, over the server's "
                             f"max_message_bytes={limit}: send fewer rows per request.")
        self._ws.send(data)
        try:
            reply = unpack(self._ws.recv(timeout=self.timeout))
        except TimeoutError:
            self.close()
            raise TimeoutError(f"{self.url}: no reply within {self.timeout} s; connection "
                               "closed.") from None
        if not isinstance(reply, dict) or reply.get("id") != rid:
            got = reply.get("id") if isinstance(reply, dict) else type(reply).__name__
            raise ServeError(f"reply {got!r} does not answer request {rid}", code="internal")
        if reply.get("type") == "error":
            raise ServeError(reply.get("message", "error reply"), code=reply.get("code", "?"),
                             key=reply.get("key"), expected=reply.get("expected"))
        return reply

    def close(self) -> None:
        """Closes the connection."""
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemotePolicy(TensorDictModuleBase):
    """A served policy as a TorchRL policy module (module docstring).

    Args:
        url: the server's ``ws://host:port``.
        token: its API token.

    Keyword Args:
        timeout: seconds to wait for a reply.

    Examples:
        >>> policy = RemotePolicy("ws://127.0.0.1:8765", timeout=5.0)
        >>> policy.seed_noise([3, 4]) is policy
        True
    """

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 30.0) -> None:
        super().__init__()
        self.url, self.token, self.timeout = str(url), token, float(timeout)
        self._client: PolicyClient | None = None
        self._announce: dict[str, Any] | None = None
        self._row_seeds: list[int] | None = None
        self._row_draws: list[int] | None = None

    # ------------------------------------------------------------------ connection
    def _connection(self) -> PolicyClient:
        if self._client is not None and not self._client.closed:
            return self._client
        if self._client is not None:  # e.g. closed by the server's idle timeout
            log.info("RemotePolicy: reconnecting to %s", self.url)
        client = PolicyClient(self.url, self.token, timeout=self.timeout)
        known = self._announce
        if known is not None and known["policy"] != client.announce["policy"]:
            client.close()
            raise ConnectionError(f"{self.url} now serves another policy than the one this "
                                  "RemotePolicy was set up with.")
        self._client, self._announce = client, client.announce
        return client

    @property
    def announce(self) -> dict[str, Any]:
        """The server's announce message (connects on first use)."""
        if self._announce is None:
            self._connection()
        return self._announce

    def close(self) -> None:
        """Closes the connection (the next call reconnects)."""
        if self._client is not None:
            self._client.close()
            self._client = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_client"] = None  # a socket does not travel: the copy connects where it runs
        return state

    # ------------------------------------------------------------------ what it reads / writes
    @property
    def in_keys(self) -> list:
        return [key_from_wire(spec["key"]) for spec in self.announce["inputs"]]

    @property
    def out_keys(self) -> list:
        out = self.announce["outputs"]
        return [key_from_wire(out["action_chunk"]), key_from_wire(out["action"]),
                *(key_from_wire(k) for k in out["refinement"].values())]

    @property
    def config(self):
        """The served policy's :class:`~sureflow_rl.modules.SUREFlowConfig`."""
        from sureflow_rl.modules.config import SUREFlowConfig

        return SUREFlowConfig.from_dict(dict(self.announce["policy"]["config"]))

    @property
    def gate(self) -> str:
        """The served sampler's gate (:func:`~sureflow_rl.modules.chunk_executor` reads it)."""
        return self.announce["sampling"]["gate"]

    @property
    def noise_row_key(self):
        """The input entry naming each row's noise stream (as the actor's ``noise_row_key``)."""
        return key_from_wire(self.announce["policy"]["noise_row_key"])

    @property
    def spec(self) -> Composite:
        """The outputs' spec, unbatched, as :attr:`SUREFlowActor.spec`."""
        cfg = self.config
        out = self.out_keys
        spec = Composite(shape=())
        spec[out[0]] = Unbounded((cfg.chunk, cfg.action_dim))
        spec[out[1]] = Unbounded((cfg.action_dim,))
        for key in out[2:]:
            spec[key] = Unbounded(())
        return spec

    # ------------------------------------------------------------------ noise
    def seed_noise(self, seeds: Sequence[int] | None) -> RemotePolicy:
        """Gives row ``i`` the noise stream seeded ``seeds[i]``, as
        :meth:`SUREFlowActor.seed_noise <sureflow_rl.modules.SUREFlowActor.seed_noise>`
        (``None`` removes them). Returns ``self``."""
        if seeds is None:
            self._row_seeds = self._row_draws = None
            return self
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seed_noise: an empty list of seeds (pass None to remove them).")
        self._row_seeds, self._row_draws = seeds, [0] * len(seeds)
        return self

    def _noise_rows(self, flat: TensorDictBase) -> list[int]:
        """Each row's stream, as the actor reads it (its ``noise_row`` entry, else positions)."""
        key = self.noise_row_key
        rows = noise_rows(flat, key, len(self._row_seeds), "RemotePolicy")
        bad = [r for r in rows if not 0 <= r < len(self._row_seeds)]
        if bad:
            raise IndexError(f"RemotePolicy: {key!r} entry {bad[0]} is out of range for the "
                             f"{len(self._row_seeds)} per-row streams set by seed_noise().")
        if len(set(rows)) != len(rows):
            raise ValueError(f"RemotePolicy: {key!r} names a stream twice in one call: {rows}.")
        return rows

    # ------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Asks the server for a chunk for every row of ``tensordict`` (batch ``[*B]``) and
        writes the outputs at :attr:`out_keys`, on the tensordict's device.

        Raises:
            KeyError: an input entry is missing (named).
            ServeError: the server's error reply (e.g. an unknown instruction).
        """
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch_shape) != 1 else tensordict
        mode = interaction_type()
        noise = "deterministic" if mode in _DETERMINISTIC else "random"
        rows = (self._noise_rows(flat)
                if self._row_seeds is not None and noise == "random" else None)
        step = int(self.announce["max_batch"])
        parts = [self._ask(flat[s:s + step], None if rows is None else rows[s:s + step], noise)
                 for s in range(0, flat.shape[0], step)]
        if rows is not None:
            for r in rows:  # each row's stream moved on by one chunk, as the actor's generators
                self._row_draws[r] += 1
        device = tensordict.device
        for i, key in enumerate(self.out_keys):
            value = torch.from_numpy(np.concatenate([p[i] for p in parts]))
            tensordict.set(key, value.reshape(*batch_shape, *value.shape[1:]).to(device))
        return tensordict

    def _ask(self, part: TensorDictBase, rows: list[int] | None, noise: str) -> list[np.ndarray]:
        """The outputs (in :attr:`out_keys` order, ``[n, ...]``) for the rows of ``part``."""
        observation: dict[Any, Any] = {}
        for spec in self.announce["inputs"]:
            key = key_from_wire(spec["key"])
            if key not in part.keys(include_nested=True):
                present = sorted(map(str, part.keys(True, True)))
                raise KeyError(f"RemotePolicy: missing input key {key!r}; present keys: "
                               f"{present}.")
            observation[tuple(spec["key"])] = self._value(part, key, spec)
        kwargs = {}
        if rows is not None:
            kwargs = {"noise_seed": [self._row_seeds[r] for r in rows],
                      "noise_index": [self._row_draws[r] for r in rows]}
        reply = self._connection().infer(observation, noise=noise, **kwargs)
        stats = reply["refinement"]
        names = list(self.announce["outputs"]["refinement"])
        return [reply["action_chunk"], reply["action"], *(stats[n] for n in names)]

    @staticmethod
    def _value(part: TensorDictBase, key, spec: dict[str, Any]) -> Any:
        n = part.shape[0]
        if spec["kind"] == "instruction":
            value = part.get(key)
            items = value.tolist() if hasattr(value, "tolist") else value
            items = [items] * n if isinstance(items, str) else list(items)
            if len(items) != n:
                raise ValueError(f"RemotePolicy: {key!r} holds {len(items)} instructions for "
                                 f"{n} rows.")
            return items
        value = part.get(key)
        if value.is_floating_point():
            value = value.float()
        return value.detach().cpu().numpy()
