"""``python -m deploy.can_relay -c CHANNEL -H 127.0.0.1 -p PORT``.

The same options as ``python -m can_remote`` for the one case the stack uses: a
virtual channel shared by every client. It listens on loopback unless told otherwise.
With ``EXO_CAN_SECRET`` set in its environment, a client must give that secret as its
URL's path (``ws://127.0.0.1:PORT/SECRET``); `exo up` makes one per run.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from deploy.can_relay.server import SECRET_ENV, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        "python -m deploy.can_relay", description="CAN relay for python-can's remote interface"
    )
    parser.add_argument("-c", "--channel", default="exo", help="the relayed channel's name")
    parser.add_argument(
        "-i",
        "--interface",
        default="virtual",
        choices=["virtual"],
        help="only a virtual channel between the clients",
    )
    parser.add_argument("-H", "--host", default="127.0.0.1", help="address to listen on")
    parser.add_argument("-p", "--port", type=int, default=54701, help="TCP port")
    parser.add_argument(
        "--max-pending",
        type=int,
        default=None,
        metavar="BYTES",
        help="per client: bytes waiting for a slow reader before its frames "
        "are dropped (default 1 MiB)",
    )
    parser.add_argument("-v", action="count", dest="verbosity", default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbosity else logging.INFO,
        format="%(asctime)s can_relay %(levelname)s %(message)s",
    )
    secret = os.environ.get(SECRET_ENV) or None
    try:
        return run(args.host, args.port, args.channel, args.max_pending, secret)
    except OSError as exc:
        logging.error("cannot listen on %s:%d: %s", args.host, args.port, exc)
        return 1


if __name__ == "__main__":
    sys.exit(main())
