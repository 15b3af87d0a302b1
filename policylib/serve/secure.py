"""A deployment's PKI and its Zenoh configs: mutual TLS and access control by role.

:func:`init_secure` writes, into one directory, a certificate authority, one certificate
per role plus one for the server, and one Zenoh config per role::

    ca.pem  ca.key                      the CA (keep ca.key offline: it issues new certificates)
    server.pem  server.key  server.json5
    <role>.pem  <role>.key  <role>.json5   for each role (controller, supervisor, trainer, operator)

Everything is Zenoh's own transport security, configured, not reimplemented: the server
listens on ``tls/<host>:<port>`` with ``transport/link/tls/enable_mtls`` (a peer must show a
certificate issued by this CA), and its ``access_control`` section (default permission
``deny``) allows each role, identified by its certificate's common name
(``cert_common_names``), only the key expressions of :class:`~policylib.serve.protocol.Keys`
it needs (:func:`role_rules`). Each role's config is a Zenoh client connecting to the
server's TLS endpoint with that role's certificate and the CA as root.

Certificates are X.509 v3: the CA has ``CA:TRUE`` with path length 0; leaves have
``CA:FALSE``, an ECDSA P-256 key, common name ``<robot>-<role>``; the server's also carries
the hosts clients connect to as subject alternative names. Private key files have mode 0600.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from policylib.errors import ConfigError
from policylib.serve.protocol import KEY_PREFIX, Keys, validate_robot
from policylib.trust.keys import make_private_dir, private_pem, write_new

logger = logging.getLogger(__name__)

#: The roles a deployment hands certificates to.
ROLES: tuple[str, ...] = ("controller", "supervisor", "trainer", "operator")
#: The name of the server's certificate and config.
SERVER = "server"
#: Default TLS port of the server.
DEFAULT_PORT = 7447
#: Default hosts the server's certificate is valid for (and the first one clients connect to).
DEFAULT_HOSTS: tuple[str, ...] = ("127.0.0.1", "localhost")
#: Validity of the CA and of the leaf certificates, in days.
CA_DAYS = 3650
LEAF_DAYS = 825
#: Zenoh ACL message types.
ALL_MESSAGES: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)


@dataclass(frozen=True)
class Grant:
    """One ACL rule of a role, as the server sees it.

    :ivar messages: Zenoh ACL message types.
    :ivar flow: ``ingress`` (from the role to the server) or ``egress`` (to the role).
    :ivar key_exprs: the key expressions allowed.
    """

    messages: tuple[str, ...]
    flow: str
    key_exprs: tuple[str, ...]


def _query(keys: Sequence[str]) -> list[Grant]:
    """The grants to query queryables on ``keys``: the query in, the reply and declaration out."""
    return [Grant(("query",), "ingress", tuple(keys)), Grant(("reply", "declare_queryable"), "egress", tuple(keys))]


def _everything(keys: Sequence[str]) -> list[Grant]:
    """The grants to do anything on ``keys``, both ways."""
    return [Grant(ALL_MESSAGES, "ingress", tuple(keys)), Grant(ALL_MESSAGES, "egress", tuple(keys))]


def view_grants(prefix: str = f"{KEY_PREFIX}/*") -> list[Grant]:
    """The grants of the network views (``policylib robots``, ``events``, ``status --watch --robot '*'``):
    the liveliness tokens and the events of every robot under ``prefix``, asked for with a wildcard.

    Zenoh's ACL allows a wildcard query or subscription only where a rule's key expression
    includes it, so a rule on ``policylib/robot0/alive`` does not let ``policylib/*/alive`` through.

    :param prefix: the robots' key prefix (``policylib/*``: every robot id, one chunk).
    :return: the grants (the subscription and the liveliness query in, the events and the tokens out).
    """
    alive, events = (f"{prefix}/alive",), (f"{prefix}/events/**",)
    return [
        Grant(("declare_subscriber",), "ingress", events),
        Grant(("put",), "egress", events),
        Grant(("liveliness_query", "declare_liveliness_subscriber"), "ingress", alive),
        Grant(("liveliness_token", "reply"), "egress", alive),
    ]


def controller_grants(k: Keys) -> list[Grant]:
    """What the controller of robot ``k.robot`` may do: query ``act`` and ``status``, publish on
    ``events/controller`` (its episode reports), never on the server's ``events``."""
    return _query([k.act, k.status]) + [
        Grant(("put",), "ingress", (k.controller_events,)),
        Grant(("declare_subscriber",), "egress", (f"{k.events}/**",)),  # who listens: declarations only
    ]


def role_rules(robot: str, role: str) -> list[Grant]:
    """What ``role`` may do on the server of ``robot``.

    Every role may read ``status`` (clients wait for the server with it). Besides:

    - controller: query ``act``; publish on ``events/controller`` (its episode reports), never
      on the server's ``events``;
    - supervisor: query ``select`` and ``prefetch``; subscribe to ``events/**`` (the server's and the
      controller's events) and query the liveliness token ``alive``, by name or with a
      wildcard for the robot id (:func:`view_grants`: ``policylib robots``, ``events``,
      ``status --watch --robot '*'``);
    - trainer: query ``adapters/add``;
    - operator and the server itself: everything under ``policylib/<robot>/**`` (the operator
      the views' wildcards too).

    :param robot: the robot id.
    :param role: one of :data:`ROLES` or :data:`SERVER`.
    :raises ConfigError: an unknown role.
    :return: the role's grants.
    """
    k = Keys(robot)
    if role in ("operator", SERVER):
        grants = _everything([f"{KEY_PREFIX}/{robot}/**"])
        return grants + view_grants() if role == "operator" else grants
    if role == "controller":
        return controller_grants(k)
    grants = _query([k.status])
    if role == "supervisor":
        grants += _query([k.select, k.prefetch])
        grants += view_grants(f"{KEY_PREFIX}/{robot}") + view_grants()
    elif role == "trainer":
        grants += _query([k.add])
    else:
        raise ConfigError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
    return grants


def common_name(robot: str, role: str) -> str:
    """The certificate common name of ``role`` on ``robot`` (``robot0-controller``)."""
    return f"{robot}-{role}"


def access_control(robot: str, roles: Sequence[str]) -> dict[str, Any]:
    """The server's Zenoh ``access_control`` section: deny by default, each role its grants.

    :param robot: the robot id.
    :param roles: the roles given certificates (the server's own grant is always added).
    :return: the section, ready for JSON.
    """
    return acl_section((role, common_name(robot, role), role_rules(robot, role)) for role in (*roles, SERVER))


def acl_section(subjects: Iterable[tuple[str, str, Sequence[Grant]]]) -> dict[str, Any]:
    """A Zenoh ``access_control`` section, deny by default, from ``(subject id, common name, grants)``.

    :param subjects: each subject's id, its certificate common name and what it may do.
    :return: the section, ready for JSON.
    """
    rules: list[dict[str, Any]] = []
    subjects_out: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for sid, cn, grants in subjects:
        ids = []
        for i, grant in enumerate(grants):
            ids.append(f"{sid}-{i}")
            rules.append(
                {
                    "id": ids[-1],
                    "messages": list(grant.messages),
                    "flows": [grant.flow],
                    "permission": "allow",
                    "key_exprs": list(grant.key_exprs),
                }
            )
        subjects_out.append({"id": sid, "cert_common_names": [cn]})
        policies.append({"id": f"{sid}-policy", "rules": ids, "subjects": [sid]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects_out,
        "policies": policies,
    }


# --------------------------------------------------------------------------- certificates


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "policylib"), x509.NameAttribute(NameOID.COMMON_NAME, cn)]
    )


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


#: The key usages a certificate of policylib never has.
_UNUSED_KEY_USAGES = dict.fromkeys(
    ("content_commitment", "key_encipherment", "data_encipherment", "key_agreement", "encipher_only", "decipher_only"),
    False,
)


def _certificate(
    cn: str, days: int, issuer: tuple[x509.Certificate, ec.EllipticCurvePrivateKey] | None, hosts: Sequence[str] = ()
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A new key and its X.509 v3 certificate for ``cn``: a CA's (self-signed, ``issuer`` ``None``) or a
    leaf's signed by ``issuer`` (the CA's certificate and key, never valid beyond it)."""
    key = ec.generate_private_key(ec.SECP256R1())
    ca = issuer is None
    now = dt.datetime.now(dt.timezone.utc)
    end = now + dt.timedelta(days=days)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn) if issuer is None else issuer[0].subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(end if issuer is None else min(end, issuer[0].not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(
            x509.KeyUsage(digital_signature=not ca, key_cert_sign=ca, crl_sign=ca, **_UNUSED_KEY_USAGES), critical=True
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    if issuer is not None:
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if hosts else [])
        builder = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False).add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer[1].public_key()), critical=False
        )
    if hosts:
        builder = builder.add_extension(_san(hosts), critical=False)
    return builder.sign(key if issuer is None else issuer[1], hashes.SHA256()), key


def create_ca(cn: str, days: int = CA_DAYS) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A self-signed CA certificate (``CA:TRUE``, path length 0) and its key.

    :param cn: the CA's common name.
    :param days: validity in days.
    :return: ``(certificate, private_key)``.
    """
    return _certificate(cn, days, None)


def issue_certificate(
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    cn: str,
    hosts: Sequence[str] = (),
    days: int = LEAF_DAYS,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A leaf certificate (X.509 v3, ``CA:FALSE``) signed by the CA, and its new key.

    :param ca_cert: the issuing CA's certificate.
    :param ca_key: the issuing CA's private key.
    :param cn: the common name (the ACL subject).
    :param hosts: host names and IP addresses the leaf serves (subject alternative names and
        the server-auth usage); empty for a client-only certificate.
    :param days: validity in days (never beyond the CA's).
    :return: ``(certificate, private_key)``.
    """
    return _certificate(cn, days, (ca_cert, ca_key), hosts)


def _write_pem(out: Path, name: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> None:
    """``<name>.pem`` (the certificate) and ``<name>.key`` (its private key, mode 0600) in ``out``."""
    write_new(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
    write_new(out / f"{name}.key", private_pem(key), 0o600)


def _write_config(path: Path, header: str, conf: dict[str, Any]) -> Path:
    """A Zenoh config file: a ``//`` comment line, then the config as JSON."""
    write_new(path, f"// {header}\n{json.dumps(conf, indent=2)}\n".encode(), 0o644)
    return path


# --------------------------------------------------------------------------- zenoh configs


def _endpoint(host: str, port: int) -> str:
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"tls/[{host}]:{port}"
    except ValueError:
        pass
    return f"tls/{host}:{port}"


def tls_config(mode: str, endpoints: Sequence[str], ca: str, cert: str, key: str) -> dict[str, Any]:
    """A Zenoh config over mutual TLS only, no scouting: a ``client`` connecting to ``endpoints``,
    or a ``peer`` or ``router`` listening on them, with its certificate and the CA as root."""
    tls: dict[str, Any] = {
        "root_ca_certificate": ca,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    if mode != "client":
        tls.update({"listen_certificate": cert, "listen_private_key": key})
    return {
        "mode": mode,
        ("connect" if mode == "client" else "listen"): {"endpoints": list(endpoints)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
    }


def server_zenoh_config(
    robot: str, roles: Sequence[str], listen: Sequence[str], ca: str, cert: str, key: str
) -> dict[str, Any]:
    """The server's Zenoh config: a peer listening on TLS endpoints with mTLS and the ACL.

    :param robot: the robot id.
    :param roles: the roles the ACL names.
    :param listen: ``tls/...`` endpoints to listen on.
    :param ca: path of the CA certificate (as the server will see it).
    :param cert: path of the server's certificate.
    :param key: path of the server's private key.
    :return: the config, ready for JSON.
    """
    return {**tls_config("peer", listen, ca, cert, key), "access_control": access_control(robot, roles)}


def client_zenoh_config(connect: Sequence[str], ca: str, cert: str, key: str) -> dict[str, Any]:
    """A role's Zenoh config: a client connecting to the server's TLS endpoints with its certificate.

    :param connect: ``tls/...`` endpoints of the server.
    :param ca: path of the CA certificate.
    :param cert: path of the role's certificate.
    :param key: path of the role's private key.
    :return: the config, ready for JSON.
    """
    return tls_config("client", connect, ca, cert, key)


@dataclass(frozen=True)
class SecureLayout:
    """What :func:`init_secure` wrote.

    :ivar dir: the directory.
    :ivar robot: the robot id.
    :ivar ca_cert, ca_key: the CA's certificate and private key files.
    :ivar certs: name (``server`` or a role) -> ``(certificate file, private key file)``.
    :ivar configs: name (``server`` or a role) -> Zenoh config file.
    :ivar common_names: name -> certificate common name.
    :ivar listen: the server's TLS endpoints.
    :ivar connect: the endpoints the roles connect to.
    """

    dir: Path
    robot: str
    ca_cert: Path
    ca_key: Path
    certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)
    configs: dict[str, Path] = field(default_factory=dict)
    common_names: dict[str, str] = field(default_factory=dict)
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()


def _check_args(robot: str, roles: Sequence[str], hosts: Sequence[str], port: int) -> tuple[str, ...]:
    validate_robot(robot, ConfigError)
    roles = tuple(dict.fromkeys(roles))
    unknown = [r for r in roles if r not in ROLES]
    if not roles or unknown:
        raise ConfigError(f"roles must be a non-empty subset of {', '.join(ROLES)}; got {', '.join(roles) or 'none'}")
    if not hosts or any(not isinstance(h, str) or not h or "/" in h or " " in h for h in hosts):
        raise ConfigError(f"hosts must be a non-empty list of host names or IP addresses, got {list(hosts)!r}")
    if not 0 < int(port) < 65536:
        raise ConfigError(f"port must be in 1..65535, got {port}")
    return roles


def init_secure(
    dir: str | Path,
    robot: str,
    roles: Sequence[str] = ROLES,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    *,
    port: int = DEFAULT_PORT,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_dir: str | Path | None = None,
) -> SecureLayout:
    """Create a CA, the server's and each role's certificate, and one Zenoh config per role.

    :param dir: the directory to write into (created if missing; no file is overwritten).
    :param robot: the robot id (the key expressions and the common names name it).
    :param roles: the roles to issue certificates for, a subset of :data:`ROLES`.
    :param hosts: names and addresses clients reach the server by (the server certificate's
        subject alternative names); the first is the default listen and connect host.
    :param port: the server's TLS port.
    :param listen: the server's ``tls/...`` endpoints (default ``tls/<hosts[0]>:<port>``).
    :param connect: the endpoints the roles connect to (default ``tls/<hosts[0]>:<port>``).
    :param config_dir: the directory the configs name for the certificate files (default: ``dir``
        resolved); set it when the files will be mounted elsewhere, e.g. in a container.
    :raises ConfigError: an invalid robot, role, host or port, or a file that already exists.
    :return: the paths written.
    """
    roles = _check_args(robot, roles, hosts, port)
    out = make_private_dir(dir)
    names = (*roles, SERVER)
    targets = [out / "ca.pem", out / "ca.key"] + [
        out / f"{n}{ext}" for n in names for ext in (".pem", ".key", ".json5")
    ]
    existing = [str(p) for p in targets if p.exists() or p.is_symlink()]
    if existing:
        raise ConfigError(f"refusing to overwrite {', '.join(existing)}; use an empty directory")
    ref = Path(config_dir) if config_dir is not None else out.resolve()
    listen = tuple(listen or (_endpoint(hosts[0], port),))
    connect = tuple(connect or (_endpoint(hosts[0], port),))
    ca_cert, ca_key = create_ca(f"policylib {robot} CA")
    _write_pem(out, "ca", ca_cert, ca_key)
    layout = SecureLayout(out, robot, out / "ca.pem", out / "ca.key", listen=listen, connect=connect)
    for name in names:
        cn = common_name(robot, name)
        cert, key = issue_certificate(ca_cert, ca_key, cn, hosts=hosts if name == SERVER else ())
        _write_pem(out, name, cert, key)
        paths = (str(ref / "ca.pem"), str(ref / f"{name}.pem"), str(ref / f"{name}.key"))
        if name == SERVER:
            conf = server_zenoh_config(robot, roles, listen, *paths)
        else:
            conf = client_zenoh_config(connect, *paths)
        header = f"Zenoh config of the {name} of robot {robot!r}, written by `policylib secure init`."
        layout.configs[name] = _write_config(out / f"{name}.json5", header, conf)
        layout.certs[name] = (out / f"{name}.pem", out / f"{name}.key")
        layout.common_names[name] = cn
    logger.info("wrote a CA and %d certificates and Zenoh configs for robot %s to %s", len(names), robot, out)
    return layout
