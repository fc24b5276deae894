"""``python -m sureflow_rl.serve POLICY_DIR``: serve a saved policy over websockets.

Usage::

    python -m sureflow_rl.serve POLICY_DIR [--host 127.0.0.1] [--port 8765] [--token TOKEN]
        [--batch-window-ms 2] [--max-batch 32] [--max-message-bytes 8388608]
        [--idle-timeout 120] [--device cpu] [--threads N]

The token may also come from the ``SUREFLOW_SERVE_TOKEN`` environment variable (a token on the
command line is visible in the process list). Stops on Ctrl-C / SIGTERM. See docs/serve.md.
"""
from __future__ import annotations

import argparse
import logging
import os

from .server import DEFAULT_HOST, DEFAULT_PORT, TOKEN_ENV, PolicyServer


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sureflow_rl.serve",
                                description="Serve a saved SUREFlow policy over websockets.")
    p.add_argument("policy", help="a saved-policy directory (or a run directory holding one)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address to listen on (default %(default)s: this machine only; any "
                        "other address needs --token)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="0: any free port")
    p.add_argument("--token", default=os.environ.get(TOKEN_ENV),
                   help=f"API token clients must send (default: ${TOKEN_ENV})")
    p.add_argument("--batch-window-ms", type=float, default=2.0,
                   help="how long a request waits for others to share its batch")
    p.add_argument("--max-batch", type=int, default=32, help="most rows per forward")
    p.add_argument("--max-message-bytes", type=int, default=8 * 2**20)
    p.add_argument("--idle-timeout", type=float, default=120.0,
                   help="seconds a connection may go without a request")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    return p


def main(argv=None) -> None:
    cli = parser()
    args = cli.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s "
                        "%(message)s")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        server = PolicyServer(
            args.policy, host=args.host, port=args.port, token=args.token,
            batch_window_ms=args.batch_window_ms, max_batch=args.max_batch,
            max_message_bytes=args.max_message_bytes, idle_timeout=args.idle_timeout,
            device=args.device,
        )
    except (ValueError, OSError) as err:  # a refused bind, a missing or unreadable policy
        cli.error(str(err))
    try:
        server.run()
    except OSError as err:  # the port is taken, the address is not this machine's
        cli.error(f"cannot listen on {args.host}:{args.port}: {err}")


if __name__ == "__main__":
    main()
