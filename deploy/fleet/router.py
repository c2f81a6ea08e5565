"""A Zenoh router as its own process: the station's, and each exo host's uplink to it.

Zenoh's own router (a session opened with ``mode: router``); nothing of ours is on the
wire. The station runs one listening on its host's address; every exo host runs an
uplink: a router on loopback that the stack's services link to (as they link to their
observers) and that links to the station's router. Routers forward only what someone
downstream subscribed to, with each sample's own congestion control: the stack's data is
``DROP``, so a cut or slow link to the station drops samples at the uplink and never
holds up a publisher of the control chain.

``python -m deploy.fleet.router --listen tcp/10.77.0.1:7447`` (station) or
``--config FILE`` (an uplink ``exo up --uplink`` writes). Runs until SIGTERM or SIGINT,
then writes its counters to ``--stats`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from exolink import keys
from exolink.access import fleet_router_acl
from exolink.config import ZenohConfig, load_config
from exolink.zenoh_session import zenoh_config

# A lost link is tried again quickly, so a restarted router or a restored cable carries
# traffic again within a second (zenoh_config sets the same for every session).
RECONNECT = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}


def router_settings(settings: ZenohConfig, device: str = keys.DEFAULT_DEVICE) -> zenoh.Config:
    """``settings`` as a router: multicast scouting off, explicit endpoints, and a router
    that keeps trying its ``connect`` endpoints for ever (a station that is down at start
    or restarts is reached once it is back)."""
    conf = zenoh_config(settings.model_copy(update={"mode": "router"}), device)
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    conf.insert_json5("listen/timeout_ms", "0")
    return conf


def run_router(
    conf: zenoh.Config, stats_path: Path | None, stop: threading.Event
) -> dict[str, Any]:
    started = time.monotonic()
    session = zenoh.open(conf)
    try:
        # In slices: a signal the kernel hands to one of zenoh's threads runs its Python
        # handler only once this thread runs Python again (exolink/node.py).
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
    stats = {"service": "router", "wall_s": round(time.monotonic() - started, 3)}
    if stats_path is not None:
        stats_path.parent.mkdir(parents=True, exist_ok=True)
        stats_path.write_text(json.dumps(stats))
    return stats


def _station_settings(conf: zenoh.Config, args: argparse.Namespace) -> None:
    """A station's router: its listener takes only the fleet's identities (usrpwd),
    over TLS with the run's certificate, and applies the fleet's access rules."""
    if args.dictionary is not None:
        conf.insert_json5(
            "transport/auth/usrpwd", json.dumps({"dictionary_file": str(args.dictionary)})
        )
    if args.tls_certificate is not None:
        conf.insert_json5(
            "transport/link/tls/listen_certificate", json.dumps(str(args.tls_certificate))
        )
        conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(args.tls_key)))
    if args.fleet_devices:
        conf.insert_json5(
            "access_control", json.dumps(fleet_router_acl(args.fleet_devices.split(",")))
        )
        conf.insert_json5("scouting/gossip/enabled", "false")


def _uplink_identity(conf: zenoh.Config, identity_file: Path, dictionary: str | None) -> None:
    """An uplink presents its device's fleet identity on the link it opens to the
    station (``{"user", "password", "root_ca"}``); its listener keeps the run's own
    dictionary, so the stack's processes still authenticate to it as before."""
    identity = json.loads(identity_file.read_text())
    usrpwd = {"user": identity["user"], "password": identity["password"]}
    if dictionary is not None:
        usrpwd["dictionary_file"] = dictionary
    conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if identity.get("root_ca"):
        conf.insert_json5(
            "transport/link/tls/root_ca_certificate", json.dumps(str(identity["root_ca"]))
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, help="an exo config: its zenoh section")
    parser.add_argument("--listen", action="append", default=[], help="endpoint (repeatable)")
    parser.add_argument("--connect", action="append", default=[], help="endpoint (repeatable)")
    parser.add_argument("--stats", type=Path, help="where to write the counters at exit")
    parser.add_argument("--identity", type=Path, help="uplink: the fleet identity (JSON)")
    parser.add_argument("--dictionary", type=Path, help="station: the fleet's usrpwd file")
    parser.add_argument("--tls-certificate", type=Path, help="station: its TLS certificate")
    parser.add_argument("--tls-key", type=Path, help="station: its TLS private key")
    parser.add_argument("--fleet-devices", help="station: the exos, e.g. exo1,exo2 (access rules)")
    args = parser.parse_args(argv)
    if (args.tls_certificate is None) != (args.tls_key is None):
        parser.error("--tls-certificate and --tls-key go together")
    if args.config is not None:
        config = load_config(args.config)
        settings, device = config.zenoh, config.run.device
        settings = settings.model_copy(
            update={
                "listen": [*settings.listen, *args.listen],
                "connect": [*settings.connect, *args.connect],
            }
        )
        conf = router_settings(settings, device)
    else:
        # The station's router: its listener may be TLS, which no stack session uses
        # (ZenohConfig refuses it), so it is configured here directly.
        for endpoint in (*args.listen, *args.connect):
            if not endpoint.startswith(("tcp/", "tls/")):
                parser.error(f"endpoint {endpoint!r} must be explicit: tcp/ADDR:PORT or tls/...")
        settings = ZenohConfig(mode="router")
        conf = router_settings(settings, keys.DEFAULT_DEVICE)
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if not args.listen and not args.connect and args.config is None:
        parser.error("give --config, --listen or --connect: a router with no endpoint is alone")
    _station_settings(conf, args)
    if args.identity is not None:
        _uplink_identity(conf, args.identity, settings.dictionary_file)

    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, lambda *_: stop.set())
    run_router(conf, args.stats, stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
