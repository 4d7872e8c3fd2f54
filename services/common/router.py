"""The bus's router process (``dreus router``): a Zenoh router in Python.

There is no zenohd binary on any registry these machines reach, so the router is zenoh-python in
``mode: router``, configured from ``deploy/zenoh/router.json5``. Several routers can be chained
(``--connect`` to another router) for multi-host or multi-hop topologies.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from pathlib import Path

import zenoh

from services.common.config import ConfigError
from services.common.process import check_endpoint, shutdown_event

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "router.json5"


ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]
READ_IN = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
READ_OUT = ["put", "delete", "reply", "liveliness_token"]


#: what an observer receives: the mission's state, never a face (sightings carry face encodings;
#: perception jobs and results carry frames, face crops and encodings; camera frames show people)
OBSERVABLE = ["dreus/*/world/**", "dreus/*/uav/*/state", "dreus/*/cells/**", "dreus/*/damage/**", "dreus/*/acks/**",
              "dreus/*/db/**", "dreus/*/alive/**", "dreus/*/chaos/**", "dreus/*/fl/**", "dreus/*/perception/stats",
              "dreus/*/perception/persons"]


def swarm_acl(swarm: list[str], observers: list[str]) -> dict:
    """Zenoh access control for an authenticated bus: ``swarm`` users may do everything; ``observers``
    (every other user in the credentials file) may only subscribe and query, so nothing they put,
    a forged sighting or a fake ack, reaches the database or the swarm, and they receive only the
    keys of ``OBSERVABLE``: no face encoding or crop reaches them (REST readers never see one either).
    Anything else is denied."""
    acl = {"enabled": True, "default_permission": "deny",
           "rules": [{"id": "swarm", "permission": "allow", "flows": ["ingress", "egress"], "messages": ALL_MESSAGES,
                      "key_exprs": ["**"]},
                     {"id": "observe-in", "permission": "allow", "flows": ["ingress"], "messages": READ_IN,
                      "key_exprs": ["dreus/**"]},
                     {"id": "observe-out", "permission": "allow", "flows": ["egress"], "messages": READ_OUT,
                      "key_exprs": OBSERVABLE}],
           "subjects": [{"id": "swarm", "usernames": list(swarm)}],
           "policies": [{"rules": ["swarm"], "subjects": ["swarm"]}]}
    if observers:
        acl["subjects"].append({"id": "observers", "usernames": list(observers)})
        acl["policies"].append({"rules": ["observe-in", "observe-out"], "subjects": ["observers"]})
    return acl


def router_config(path: Path = DEFAULT_CONFIG, listen: list[str] | None = None,
                  connect: list[str] | None = None, credentials: str | None = None,
                  swarm_users: list[str] | None = None) -> zenoh.Config:
    """The router's Zenoh config; ``credentials``: a file of ``user:password`` lines that clients must
    present (Zenoh's user/password authentication), checked to exist and be well formed;
    ``swarm_users``: the users allowed to write (see :func:`swarm_acl`), the others only read."""
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own error type for a bad file
        raise ConfigError(f"config: {path}: {str(exc).split(' at ')[0]}") from None
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if credentials:
        users = check_credentials(Path(credentials))
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(credentials).resolve())))
        if swarm_users:
            unknown = sorted(set(swarm_users) - set(users))
            if unknown:
                raise ConfigError(f"swarm-users: {', '.join(unknown)} not in {credentials}")
            conf.insert_json5("access_control", json.dumps(
                swarm_acl(list(swarm_users), [u for u in users if u not in swarm_users])))
    elif swarm_users:
        raise ConfigError("swarm-users: needs --credentials (users must authenticate)")
    return conf


def check_credentials(path: Path) -> list[str]:
    """The users of a well-formed ``user:password`` file, else a ConfigError naming the line."""
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise ConfigError(f"credentials: cannot read {path} ({exc.strerror})") from None
    for n, line in enumerate(lines, 1):
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ConfigError(f"credentials: {path} line {n} is not user:password")
    return [ln.partition(":")[0] for ln in lines]


def locators(session: zenoh.Session) -> list[str]:
    """The endpoints the router really listens on (port 0 resolved), from its admin space."""
    for reply in session.get(f"@/{session.info.zid()}/router"):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_bytes()).get("locators", []))
    return []


def main(conf: zenoh.Config, stop: threading.Event | None = None, close_timeout_s: float | None = None) -> int:
    """Run a router until ``stop`` is set; prints its endpoints as one JSON line first.

    ``close_timeout_s`` (the CLI's): closing the session can hang for many seconds while Zenoh waits on a
    link to a client that was SIGKILLed; a router being stopped has nothing left to deliver, so after that
    long the process exits anyway, and once closed it exits at once too (``os._exit``, skipping the
    interpreter's teardown; only for a process that is the router alone)."""
    stop = stop or shutdown_event()
    session = zenoh.open(conf)
    print(json.dumps({"router": str(session.info.zid()), "endpoints": locators(session)}), flush=True)
    # never an untimed wait: a SIGTERM that the kernel hands to one of Zenoh's runtime threads only
    # flags Python's handler, which runs when the main thread next executes bytecode; a main thread
    # asleep in an untimed wait then never wakes (a stopped router hung for over 60 s, now and then)
    while not stop.wait(0.2):
        pass
    if close_timeout_s is None:
        session.close()
        return 0
    closer = threading.Thread(target=session.close, daemon=True)
    closer.start()
    closer.join(close_timeout_s)
    if closer.is_alive():
        sys.stderr.write(f"router: session did not close within {close_timeout_s:g} s; exiting\n")
    # the interpreter's own teardown (Zenoh's runtime threads, module finalisers) took over 10 s on a
    # loaded machine; a router has nothing left to flush once its session is closed or given up on
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main(router_config()))
