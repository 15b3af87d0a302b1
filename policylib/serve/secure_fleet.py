"""One CA for a fleet: certificates, Zenoh configs and a per-robot ACL held by a Zenoh router.

:func:`init_fleet` writes, into one directory::

    ca.pem  ca.key                                   the fleet's CA (keep ca.key offline)
    router.pem  router.key  router.json5             the router: TLS listener, mTLS, the ACL
    <robot>-server.{pem,key,json5}                   each robot's server (policylib serve)
    <robot>-controller.{pem,key,json5}               each robot's controller
    supervisor.*  trainer.*  operator.*  registry.*  the fleet-wide roles and the registry
    fleet.json                                       robots, hosts, port (what add-robot extends)

Every program but the router is a Zenoh client of the router (``tls/<host>:<port>``) with its own
certificate; the router (a Python session in router mode is a real router:
``python -m policylib.serve.secure_fleet router DIR/router.json5``, or ``zenohd -c``) enforces
the ACL on the identity each TLS handshake proved (``cert_common_names``), default deny:

- ``<robot>-server``: everything under ``policylib/<robot>/**``, and reading the registry;
- ``<robot>-controller``: ``act`` and ``status`` of that robot, and its ``events``, nothing else;
- ``supervisor``: ``select``, ``prefetch`` and ``status`` of every robot, their events and liveliness tokens;
- ``trainer``: the registry's ``publish``, nothing else;
- ``registry``: answering the registry's keys (it cannot query them);
- ``operator``: everything under ``policylib/**``.

:func:`add_robot` issues one more robot's two certificates with the same CA and rewrites the
router's config (restart the router to apply it); no other certificate changes.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import serialization

from policylib.errors import ConfigError
from policylib.serve.protocol import KEY_PREFIX, Keys, validate_robot
from policylib.serve.protocol import registry as rp
from policylib.serve.secure import (
    DEFAULT_HOSTS,
    DEFAULT_PORT,
    Grant,
    _endpoint,
    _everything,
    _query,
    _write_config,
    _write_pem,
    acl_section,
    client_zenoh_config,
    controller_grants,
    create_ca,
    issue_certificate,
    tls_config,
    view_grants,
)
from policylib.trust.keys import make_private_dir, read_bounded

logger = logging.getLogger(__name__)

__all__ = ["FLEET_ROLES", "ROBOT_ROLES", "FleetLayout", "add_robot", "fleet_access_control", "init_fleet"]

#: Fleet-wide roles (one certificate each) and the per-robot ones (``<robot>-<role>``).
FLEET_ROLES: tuple[str, ...] = ("supervisor", "trainer", "operator", "registry")
ROBOT_ROLES: tuple[str, ...] = ("server", "controller")
ROUTER = "router"
MANIFEST = "fleet.json"
#: Largest manifest, certificate or key file of a fleet directory read.
MAX_PKI_FILE = 1 << 20


def fleet_rules(name: str) -> list[Grant]:
    """What the holder of certificate ``name`` (``supervisor``, ``r1-server``, ...) may do, at the router.

    :raises ConfigError: an unknown name.
    """
    reads = [rp.registry_key(e) for e in rp.REGISTRY_READS]
    if name == "operator":
        return _everything([f"{KEY_PREFIX}/**"])
    if name == "registry":  # answers the registry's keys, never queries them (nor publishes through them)
        keys = tuple(rp.registry_key(e) for e in rp.REGISTRY_ENDPOINTS)
        return [Grant(("declare_queryable", "reply"), "ingress", keys), Grant(("query",), "egress", keys)]
    if name == "trainer":
        return _query([rp.registry_key(rp.PUBLISH)])
    if name == "supervisor":
        star = f"{KEY_PREFIX}/*"  # robot ids are one chunk: * matches each
        # the views: every robot's events (the server's and the controller's) and liveliness tokens
        return _query([f"{star}/select", f"{star}/prefetch", f"{star}/status"]) + view_grants(star)
    robot, _, role = name.rpartition("-")
    if role not in ROBOT_ROLES or not robot:
        raise ConfigError(f"unknown fleet certificate {name!r}")
    if role == "server":
        return _everything([f"{KEY_PREFIX}/{robot}/**"]) + _query(reads)
    return controller_grants(Keys(robot))


def _names(robots: Sequence[str]) -> list[str]:
    return [*FLEET_ROLES, *(f"{r}-{role}" for r in robots for role in ROBOT_ROLES)]


def fleet_access_control(robots: Sequence[str]) -> dict[str, Any]:
    """The router's ``access_control`` section for a fleet of ``robots``: deny by default, each name its grants."""
    return acl_section((name, name, fleet_rules(name)) for name in _names(robots))


@dataclass
class FleetLayout:
    """What :func:`init_fleet` or :func:`add_robot` wrote (``configs``: name -> Zenoh config file)."""

    dir: Path
    robots: list[str]
    listen: tuple[str, ...]
    configs: dict[str, Path] = field(default_factory=dict)


def _check_robots(robots: Sequence[str]) -> list[str]:
    ids = list(dict.fromkeys(robots))
    if not ids or len(ids) != len(robots):
        raise ConfigError(f"a fleet needs robot ids, each once; got {list(robots)}")
    for r in ids:
        validate_robot(r, ConfigError)
        if r == rp.REGISTRY:
            raise ConfigError(f"robot id {r!r} is reserved: policylib/{r}/... are the registry's keys")
    return ids


def _issue(out: Path, ref: Path, ca: tuple[x509.Certificate, Any], name: str, connect: Sequence[str]) -> Path:
    for ext in (".pem", ".key", ".json5"):
        if (out / f"{name}{ext}").exists():
            raise ConfigError(f"refusing to overwrite {out / (name + ext)}")
    _write_pem(out, name, *issue_certificate(ca[0], ca[1], name))
    conf = client_zenoh_config(connect, str(ref / "ca.pem"), str(ref / f"{name}.pem"), str(ref / f"{name}.key"))
    header = f"Zenoh config of {name!r} in a policylib fleet, written by `policylib secure init`."
    return _write_config(out / f"{name}.json5", header, conf)


def _write_router(out: Path, manifest: dict[str, Any]) -> Path:
    ref = Path(manifest["config_dir"])
    conf = {
        **tls_config(
            "router", manifest["listen"], str(ref / "ca.pem"), str(ref / "router.pem"), str(ref / "router.key")
        ),
        "access_control": fleet_access_control(manifest["robots"]),
    }
    text = "// The fleet's Zenoh router (mTLS + per-robot ACL), written by `policylib secure`.\n" + json.dumps(
        conf, indent=2
    )
    tmp = out / ".router.json5.tmp"
    tmp.write_text(text + "\n")
    os.replace(tmp, out / "router.json5")
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return out / "router.json5"


def init_fleet(
    dir: str | Path,
    robots: Sequence[str],
    hosts: Sequence[str] = DEFAULT_HOSTS,
    *,
    port: int = DEFAULT_PORT,
    config_dir: str | Path | None = None,
) -> FleetLayout:
    """One CA, the router's certificate and ACL, and a certificate and config for every program of a fleet.

    :param dir: the directory to write into (created if missing; no file is overwritten).
    :param robots: the robot ids.
    :param hosts: names and addresses the router is reached by (its certificate's subject
        alternative names); the first is the listen and connect host.
    :param port: the router's TLS port.
    :param config_dir: the directory the configs name for the certificate files (default: ``dir`` resolved).
    :raises ConfigError: an invalid or reserved robot id, no host, a bad port, a file that exists.
    """
    ids = _check_robots(robots)
    if not hosts or not 0 < int(port) < 65536:
        raise ConfigError(f"a fleet needs a router host and a port in 1..65535; got {list(hosts)}, {port}")
    out = make_private_dir(dir)
    if any((out / n).exists() for n in ("ca.pem", "ca.key", "router.json5", MANIFEST)):
        raise ConfigError(f"refusing to overwrite the fleet in {out}; use an empty directory")
    ref = Path(config_dir) if config_dir is not None else out.resolve()
    endpoint = _endpoint(hosts[0], port)
    ca = create_ca("policylib fleet CA")
    _write_pem(out, "ca", *ca)
    _write_pem(out, ROUTER, *issue_certificate(ca[0], ca[1], ROUTER, hosts=hosts))
    layout = FleetLayout(out, ids, (endpoint,))
    for name in _names(ids):
        layout.configs[name] = _issue(out, ref, ca, name, [endpoint])
    manifest = {"robots": ids, "hosts": list(hosts), "port": int(port), "listen": [endpoint], "config_dir": str(ref)}
    layout.configs[ROUTER] = _write_router(out, manifest)
    logger.info("wrote a fleet CA, a router and %d certificates for %d robots to %s", len(ids) * 2 + 4, len(ids), out)
    return layout


def add_robot(dir: str | Path, robot: str) -> FleetLayout:
    """Issue ``robot``'s server and controller certificates with the fleet's CA; extend the router's ACL.

    No other certificate is re-issued; restart the router to apply its new config.

    :raises ConfigError: not a fleet directory, the robot is already in it, or an invalid id.
    """
    out = Path(dir)
    try:  # the one bounded reader: a FIFO or a device in the directory is refused, never read
        manifest = json.loads(read_bounded(out / MANIFEST, MAX_PKI_FILE, "fleet manifest"))
        ca_cert = x509.load_pem_x509_certificate(read_bounded(out / "ca.pem", MAX_PKI_FILE, "CA certificate"))
        ca_key = serialization.load_pem_private_key(read_bounded(out / "ca.key", MAX_PKI_FILE, "CA key"), password=None)
    except (ConfigError, ValueError) as e:
        raise ConfigError(
            f"{out} is not a fleet made by `policylib secure init --robot ... --robot ...`: {e}"
        ) from None
    if robot in manifest["robots"]:
        raise ConfigError(f"robot {robot!r} is already in the fleet {out}")
    manifest["robots"] = _check_robots([*manifest["robots"], robot])
    layout = FleetLayout(out, manifest["robots"], tuple(manifest["listen"]))
    for role in ROBOT_ROLES:
        name = f"{robot}-{role}"
        layout.configs[name] = _issue(out, Path(manifest["config_dir"]), (ca_cert, ca_key), name, manifest["listen"])
    layout.configs[ROUTER] = _write_router(out, manifest)
    logger.info("added robot %s to the fleet in %s (restart the router to apply its ACL)", robot, out)
    return layout


def run_router(config_file: str | Path) -> int:
    """Run a Zenoh router (a Python session in router mode) with ``config_file`` until SIGTERM or SIGINT.

    :raises NetworkError: the router cannot listen.
    :return: the exit code.
    """
    from policylib.serve import zconfig
    from policylib.serve.process import run_until_signal

    conf = zconfig.build_config(None, config_file=config_file)

    class _Router:
        def __enter__(self) -> _Router:
            self.session = zconfig.open_session(conf)
            logger.info("router serving: %s", zconfig.describe_links(conf))
            return self

        def __exit__(self, *exc: object) -> None:
            self.session.close()

    return run_until_signal(_Router())  # type: ignore[arg-type]
