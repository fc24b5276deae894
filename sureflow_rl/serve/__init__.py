"""Serving a trained policy to a robot: a websocket policy server and its clients.

On a robot the policy runs on a GPU box and the control loop elsewhere.
``python -m sureflow_rl.serve POLICY_DIR`` serves a saved policy
(:func:`~sureflow_rl.training.load_policy`) over websockets with msgpack-encoded numpy arrays, as
openpi's policy servers do; several clients are batched together and each row's noise is named
by its request, so a reply never depends on who else is connected. See docs/serve.md.

- :class:`PolicyServer` (:mod:`~sureflow_rl.serve.server`): the server, dynamic batching,
  security limits, error replies.
- :class:`PolicyClient`, :class:`RemotePolicy` (:mod:`~sureflow_rl.serve.client`): a blocking
  numpy client, and a TorchRL policy module over it with the actor's ``seed_noise`` protocol.
- :mod:`~sureflow_rl.serve.wire`: the message encoding; :mod:`~sureflow_rl.serve.schema`: the
  announce message and the checking of requests; :mod:`~sureflow_rl.serve.noise`: per-row noise.

``websockets`` and ``msgpack`` are optional dependencies (``pip install 'sureflow_rl[serve]'``),
imported on first use.

Examples:
    >>> from sureflow_rl.serve import PROTOCOL, PROTOCOL_VERSION
    >>> PROTOCOL, PROTOCOL_VERSION
    ('sureflow_rl.serve', 1)
"""
from __future__ import annotations

from .client import PolicyClient, RemotePolicy
from .schema import PolicySchema, RequestError
from .server import DEFAULT_HOST, DEFAULT_PORT, TOKEN_ENV, PolicyServer, is_loopback
from .wire import PROTOCOL, PROTOCOL_VERSION, ServeError, WireError, pack, unpack

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "PROTOCOL",
    "PROTOCOL_VERSION",
    "TOKEN_ENV",
    "PolicyClient",
    "PolicyServer",
    "PolicySchema",
    "RemotePolicy",
    "RequestError",
    "ServeError",
    "WireError",
    "is_loopback",
    "pack",
    "unpack",
]
