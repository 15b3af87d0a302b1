"""The Docker deployment: docker/compose.yaml, docker/Dockerfile and .dockerignore.

The tests need no Docker engine. The compose file is checked three ways:

- Compose v2's own ``config`` (the ``compose-go`` package ships the binary): it validates the
  file against the compose-spec schema and resolves anchors, overlays and variables;
- the deployment's invariants, on that resolved model and on the file parsed with PyYAML
  (loopback-only published port, every service on its role's Zenoh config and certificates,
  one init, health checks and the conditions that wait for them, a trainer that resumes);
- the ``certs-init`` script itself, run on a temporary directory, then real Zenoh sessions
  over mutual TLS on 127.0.0.1: a router with the router bundle, the server and each role
  with theirs, each role getting exactly what its ACL allows.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker" / "compose.yaml"
TRUST_OVERLAY = ROOT / "docker" / "compose.trust.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"

#: policylib service -> the bundle (and Zenoh config) it runs with.
ROLE_OF = {"policy-server": "server", "controller": "controller", "supervisor": "supervisor", "trainer": "trainer"}
ONE_SHOTS = ("certs-init", "store-init")
LOOPBACK = ("127.0.0.1", "::1", "[::1]", "localhost")
GET_TIMEOUT = 1.5


# --------------------------------------------------------------------------- helpers


def _compose_binary() -> list[str] | None:
    """The command of Compose v2 or later: the compose-go package's binary, else one on PATH."""
    candidates: list[list[str]] = []
    try:
        import compose  # the compose-go package

        candidates.append([str(Path(compose.__file__).parent / "docker-compose")])
    except ImportError:
        pass
    if shutil.which("docker-compose"):
        candidates.append([shutil.which("docker-compose")])
    if shutil.which("docker"):
        candidates.append([shutil.which("docker"), "compose"])
    for cmd in candidates:
        if not os.access(cmd[0], os.X_OK):
            continue
        try:
            out = subprocess.run([*cmd, "version"], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired):  # e.g. a binary for another platform
            continue
        major = re.search(r"Docker Compose version v?(\d+)\.", out.stdout)
        if out.returncode == 0 and major and int(major.group(1)) >= 2:
            return cmd
    return None


COMPOSE_V2 = _compose_binary()
needs_compose = pytest.mark.skipif(COMPOSE_V2 is None, reason="Compose v2 not installed (pip install compose-go)")


def _compose_config(
    tmp_path: Path, *files: Path, profiles: tuple[str, ...] = ("train",), **env: str
) -> subprocess.CompletedProcess[str]:
    """``docker compose config --format json`` (every profile) without the compose variables set."""
    args = [*COMPOSE_V2, *(a for f in files for a in ("-f", str(f)))]
    args += [*(a for p in profiles for a in ("--profile", p)), "config", "--format", "json"]
    clean = {"PATH": os.environ.get("PATH", ""), "HOME": str(tmp_path), **env}
    return subprocess.run(args, capture_output=True, text=True, env=clean, cwd=tmp_path)


_VAR = re.compile(r"\$\$|\$\{(\w+)(?::?[-?]([^}]*))?\}")


def _interpolate(value: Any) -> Any:
    """Compose's variable syntax with every variable unset: ``${X:-d}`` -> ``d``, ``$$`` -> ``$``."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: "$" if m.group(0) == "$$" else (m.group(2) or ""), value)
    if isinstance(value, list):
        return [_interpolate(v) for v in value]
    if isinstance(value, dict):
        return {k: _interpolate(v) for k, v in value.items()}
    return value


def _raw_model() -> dict[str, Any]:
    """The compose file as PyYAML reads it (merge keys resolved), variables at their defaults."""
    doc = yaml.safe_load(COMPOSE.read_text())
    return {k: v for k, v in _interpolate(doc).items() if not k.startswith("x-")}


def _text(value: Any) -> str:
    return " ".join(value) if isinstance(value, list) else str(value or "")


def _port_host(port: Any) -> str | None:
    """The host address a port entry publishes on (``None``: every interface)."""
    if isinstance(port, dict):
        return port.get("host_ip") or None
    parts = str(port).rsplit(":", 2)
    return parts[0] if len(parts) == 3 and parts[0] else None


def _volumes(service: dict[str, Any]) -> list[dict[str, Any]]:
    """A service's volumes in the long syntax."""
    out = []
    for v in service.get("volumes", []):
        if isinstance(v, str):
            source, target, *mode = v.split(":")
            out.append({"type": "volume", "source": source, "target": target, "read_only": mode == ["ro"]})
        else:
            out.append(v)
    return out


def _check_invariants(model: dict[str, Any]) -> None:
    """The security and robustness invariants of the compose model (raw or resolved)."""
    services = model["services"]
    assert {"certs-init", "router", "store-init", *ROLE_OF} <= set(services)
    # nothing is published beyond loopback
    for name, svc in services.items():
        for port in svc.get("ports", []):
            assert _port_host(port) in LOOPBACK, f"{name} publishes {port} beyond loopback"
    assert services["router"].get("ports"), "the router's port is published (on loopback) for host tools"
    # one init per container: Docker's, never a second one in the entrypoint
    for name, svc in services.items():
        assert svc.get("init") is True, f"{name} runs without an init"
        assert "tini" not in _text(svc.get("entrypoint")) + _text(svc.get("command")), name
    # every certificate volume mount but certs-init's is one bundle, read-only, at /certs
    for name, svc in services.items():
        certs = [v for v in _volumes(svc) if v.get("source") == "certs"]
        if name == "certs-init":
            assert [v["target"] for v in certs] == ["/pki"]
            continue
        expected = {"router": "router", **ROLE_OF}.get(name)
        if expected is None:
            assert not certs, f"{name} mounts certificates it does not need"
            continue
        assert len(certs) == 1 and certs[0]["target"] == "/certs" and certs[0].get("read_only") is True, name
        assert certs[0].get("volume", {}).get("subpath") == expected, f"{name} mounts another role's bundle"
    # every policylib program opens its session with its role's config; nothing plain or insecure
    for name, role in ROLE_OF.items():
        svc = services[name]
        cmd = _text(svc.get("command"))
        assert f"--zenoh-config /certs/{role}.json5" in cmd, f"{name} does not use its role's config"
        assert "tcp/" not in cmd and "--insecure" not in cmd and "--connect" not in cmd, name
    router = services["router"]
    assert _text(router["command"]).startswith("-c /certs/router.json5"), "the router runs on the router bundle"
    assert "-l" not in router["command"] and "--listen" not in router["command"], (
        "the router listens where its config says"
    )
    # health checks, and the conditions that wait for them
    for name in ("router", "policy-server"):
        test = services[name].get("healthcheck", {}).get("test")
        assert test and test[0] in ("CMD", "CMD-SHELL"), f"{name} has no health check"
    assert "--zenoh-config /certs/server.json5" in _text(services["policy-server"]["healthcheck"]["test"])
    wants = {
        "router": {"certs-init": "service_completed_successfully"},
        "policy-server": {"router": "service_healthy", "store-init": "service_completed_successfully"},
        "controller": {"policy-server": "service_healthy"},
        "supervisor": {"policy-server": "service_healthy"},
        "trainer": {"policy-server": "service_healthy"},
    }
    for name, deps in wants.items():
        got = services[name].get("depends_on")
        assert isinstance(got, dict), f"{name}: depends_on without conditions"
        for dep, condition in deps.items():
            assert got[dep]["condition"] == condition, f"{name} -> {dep}"
    # the trainer resumes an interrupted run and does not train a finished one again
    script = _text(services["trainer"]["command"])
    assert "--resume" in script and "is_resumable()" in script and "is_finished()" in script


def _certs_init_script() -> str:
    return yaml.safe_load(COMPOSE.read_text())["services"]["certs-init"]["command"][0]


def _run_certs_init(directory: Path, **env: str) -> subprocess.CompletedProcess[str]:
    environ = {k: v for k, v in os.environ.items() if k not in ("CERTS_MOUNT", "ROBOT", "TLS_HOSTS")}
    environ.update({"CERTS_DIR": str(directory), **env})
    return subprocess.run([sys.executable, "-c", _certs_init_script()], capture_output=True, text=True, env=environ)


# --------------------------------------------------------------------------- the compose file


def test_compose_file_invariants_as_written():
    _check_invariants(_raw_model())


@needs_compose
def test_compose_v2_config_validates_and_keeps_the_invariants(tmp_path):
    out = _compose_config(tmp_path, COMPOSE)
    assert out.returncode == 0, out.stderr
    model = json.loads(out.stdout)
    _check_invariants(model)
    ports = model["services"]["router"]["ports"]
    assert [(p["host_ip"], int(p["published"]), p["target"]) for p in ports] == [("127.0.0.1", 7447, 7447)]
    assert "train" in model["services"]["trainer"]["profiles"]
    default = _compose_config(tmp_path, COMPOSE, profiles=())
    assert default.returncode == 0, default.stderr
    assert set(json.loads(default.stdout)["services"]) == set(model["services"]) - {"trainer"}


@needs_compose
def test_compose_publish_address_is_the_operators_choice(tmp_path):
    out = _compose_config(tmp_path, COMPOSE, PUBLISH_ADDR="192.0.2.10")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["services"]["router"]["ports"][0]["host_ip"] == "192.0.2.10"


@needs_compose
def test_compose_trust_overlay(tmp_path):
    keys = tmp_path / "trusted"
    keys.mkdir()
    signing = tmp_path / "alice.key"
    signing.write_text("")
    missing = _compose_config(tmp_path, COMPOSE, TRUST_OVERLAY, SIGNING_KEY=str(signing))
    assert missing.returncode != 0 and "TRUST_DIR" in missing.stderr
    no_key = _compose_config(tmp_path, COMPOSE, TRUST_OVERLAY, TRUST_DIR=str(keys))
    assert no_key.returncode != 0 and "SIGNING_KEY" in no_key.stderr
    out = _compose_config(tmp_path, COMPOSE, TRUST_OVERLAY, TRUST_DIR=str(keys), SIGNING_KEY=str(signing))
    assert out.returncode == 0, out.stderr
    model = json.loads(out.stdout)
    _check_invariants(model)
    server = model["services"]["policy-server"]
    assert server["command"][-2:] == ["--trust", "/trust"] and "--metrics-port" in server["command"]
    trust = [v for v in server["volumes"] if v["target"] == "/trust"]
    assert trust and trust[0]["source"] == str(keys) and trust[0]["read_only"] is True
    # the server waits for trust-init, which signs the store with the key before it starts
    assert server["depends_on"]["trust-init"]["condition"] == "service_completed_successfully"
    init = model["services"]["trust-init"]
    assert init["depends_on"]["store-init"]["condition"] == "service_completed_successfully"
    mounts = {v["target"]: v for v in init["volumes"]}
    assert mounts["/keys/signing.key"]["source"] == str(signing) and mounts["/keys/signing.key"]["read_only"]
    assert mounts["/trust"]["source"] == str(keys) and mounts["/data"]["source"] == "store"


@needs_compose
def test_compose_v2_rejects_an_invalid_file(tmp_path):
    bad = tmp_path / "compose.yaml"
    bad.write_text(COMPOSE.read_text().replace("healthcheck:\n      test:", "healthcheck:\n      tset:", 1))
    out = _compose_config(tmp_path, bad)
    assert out.returncode != 0 and "tset" in out.stderr


# --------------------------------------------------------------------------- certs-init


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("certs")
    out = _run_certs_init(root)
    assert out.returncode == 0, out.stderr
    return root


def test_certs_init_writes_one_bundle_per_service(bundles):
    names = {
        "router": "server",
        "server": "server",
        **{r: r for r in ("controller", "supervisor", "trainer", "operator")},
    }
    assert {p.name for p in bundles.iterdir()} == {"pki", *names}
    for bundle, cert in names.items():
        files = {p.name for p in (bundles / bundle).iterdir()}
        assert files == {"ca.pem", f"{cert}.pem", f"{cert}.key", f"{bundle}.json5"}, bundle
        assert stat.S_IMODE((bundles / bundle / f"{cert}.key").stat().st_mode) == 0o600
        conf = json.loads((bundles / bundle / f"{bundle}.json5").read_text().split("\n", 1)[1])
        tls = conf["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True and conf["transport"]["link"]["protocols"] == ["tls"]
        assert tls["connect_private_key"] == str((bundles / bundle / f"{cert}.key").resolve())
    router = json.loads((bundles / "router" / "router.json5").read_text().split("\n", 1)[1])
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert router["access_control"]["default_permission"] == "deny"
    server = json.loads((bundles / "server" / "server.json5").read_text().split("\n", 1)[1])
    assert server["mode"] == "client" and server["connect"]["endpoints"] == ["tls/router:7447"]
    assert "access_control" not in server


def test_certs_init_is_idempotent_and_refuses_another_robot(bundles):
    ca = (bundles / "pki" / "ca.pem").read_bytes()
    again = _run_certs_init(bundles)
    assert again.returncode == 0, again.stderr
    assert "keeping the PKI" in again.stdout and (bundles / "pki" / "ca.pem").read_bytes() == ca
    other = _run_certs_init(bundles, ROBOT="robot1")
    assert other.returncode != 0 and "not ROBOT='robot1'" in other.stderr
    hosts = _run_certs_init(bundles, TLS_HOSTS="router,192.0.2.10")
    assert hosts.returncode != 0 and "not TLS_HOSTS=router,192.0.2.10" in hosts.stderr


def test_certs_init_configs_name_the_mount_point(tmp_path):
    out = _run_certs_init(tmp_path, CERTS_MOUNT="/certs")
    assert out.returncode == 0, out.stderr
    conf = json.loads((tmp_path / "controller" / "controller.json5").read_text().split("\n", 1)[1])
    tls = conf["transport"]["link"]["tls"]
    assert (tls["root_ca_certificate"], tls["connect_certificate"], tls["connect_private_key"]) == (
        "/certs/ca.pem",
        "/certs/controller.pem",
        "/certs/controller.key",
    )


# --------------------------------------------------------------------------- the bundles over TLS


def _session(bundles: Path, name: str, endpoint: str, listen: bool = False):
    import zenoh

    conf = zenoh.Config.from_file(str(bundles / name / f"{name}.json5"))
    conf.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def _replies(session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=GET_TIMEOUT) if r.ok is not None]


def _answer_ok(key: str):
    return lambda query: query.reply(key, b"ok")


def _wait_for(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_router_bundle_enforces_each_roles_acl(bundles):
    import zenoh

    from policylib.serve.protocol import Keys
    from policylib.serve.zconfig import free_port

    keys = Keys("robot0")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = _session(bundles, "router", endpoint, listen=True)
    server = _session(bundles, "server", endpoint)
    sessions = [server, router]
    try:
        keep = [server.declare_queryable(k, _answer_ok(k)) for k in (keys.act, keys.select, keys.status, keys.add)]
        events: list[bytes] = []
        roles = {role: _session(bundles, role, endpoint) for role in ("controller", "supervisor", "trainer")}
        sessions += list(roles.values())
        keep.append(
            roles["supervisor"].declare_subscriber(f"{keys.events}/**", lambda s: events.append(s.payload.to_bytes()))
        )
        assert _wait_for(lambda: _replies(roles["controller"], keys.status) == [b"ok"])
        assert _replies(roles["controller"], keys.act) == [b"ok"]
        assert _replies(roles["supervisor"], keys.select) == [b"ok"]
        assert _replies(roles["trainer"], keys.add) == [b"ok"]
        assert _replies(roles["controller"], keys.select) == []
        assert _replies(roles["supervisor"], keys.add) == []
        assert _replies(roles["trainer"], keys.act) == []

        def delivered() -> bool:
            roles["trainer"].put(keys.events, b"forged")
            roles["controller"].put(keys.events, b"forged")  # the server's key: not the controller's
            roles["controller"].put(keys.controller_events, b"episode")
            return b"episode" in events

        assert _wait_for(delivered)
        assert b"forged" not in events
        bare = zenoh.Config()
        bare.insert_json5("mode", '"client"')
        bare.insert_json5("connect/endpoints", json.dumps([endpoint]))
        bare.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(bundles / "router" / "ca.pem")))
        with pytest.raises(zenoh.ZError):
            sessions.append(zenoh.open(bare))
    finally:
        for s in reversed(sessions):
            s.close()


# --------------------------------------------------------------------------- image and context


def _dockerignore() -> list[str]:
    lines = (line.strip() for line in DOCKERIGNORE.read_text().splitlines())
    return [line for line in lines if line and not line.startswith("#")]


def test_dockerignore_excludes_venv_runs_git_and_caches():
    patterns = set(_dockerignore())
    assert {".venv", "runs", ".git", "**/*.egg-info", "**/__pycache__", ".pytest_cache"} <= patterns
    assert not any(p.startswith("!") for p in patterns)


def test_dockerignore_keeps_what_the_image_copies():
    copied = set()
    for line in DOCKERFILE.read_text().splitlines():
        if line.startswith("COPY ") and "--from" not in line:
            copied.update(line.split()[1:-1])
    assert copied == {"pyproject.toml", "README.md", "policylib", "adapters_store", "supervisor", "examples"}
    patterns = _dockerignore()
    for path in copied:
        assert path not in patterns and not any(path.startswith(p.rstrip("/") + "/") for p in patterns), path
    # the DEMO key the shipped library is verified with ships in the package data
    assert not any(
        p.endswith(".key") or p.endswith(".pub") or p.startswith("policylib/library/data/demo") for p in patterns
    )


def _stages() -> dict[str, str]:
    """Dockerfile stage name -> its text."""
    parts = re.split(r"^FROM\s+\S+\s+AS\s+(\S+)\s*$", DOCKERFILE.read_text(), flags=re.MULTILINE)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def test_dockerfile_checks_the_installed_package_in_each_target():
    stages = _stages()
    assert list(stages) == ["base", "robot", "full"], "the last stage (the default target) is the full image"
    for target in ("robot", "full"):
        text = stages[target]
        entry = re.search(r"^ENTRYPOINT\s+(\[.*\])$", text, flags=re.MULTILINE)
        assert entry and json.loads(entry.group(1)) == ["policylib"], "one init: Docker's (--init, init: true)"
        checks = [run for run in re.split(r"^RUN ", text, flags=re.MULTILINE) if "python -c" in run]
        assert len(checks) == 1, target
        check = checks[0]
        before = check[: check.index("python -c")]
        assert "cd /" in before and "rm -rf /src" in before, f"{target}: the check must not see the source tree"
        assert "site-packages" in check
    assert "pip install --no-deps ." in stages["robot"] and "[train]" not in stages["robot"]
    assert "'torch'" in stages["robot"] and "find_spec" in stages["robot"], "the robot image holds no torch"
    assert 'pip install ".[train]"' in stages["full"]
