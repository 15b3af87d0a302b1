"""Signed adapters and the protected server, end to end: real ``policylib`` processes, real
Zenoh sessions over mutual TLS on 127.0.0.1, keys and certificates generated in the test.

One server (robot ``rt``) runs with ``--trust`` on a trust directory and the server config of
``policylib secure init``; the tests push (``adapters/add``) and select adapters that are
unsigned, signed by an untrusted key, or signed over another adapter, base or task, and check
that each is refused with ``untrusted_adapter`` while the previous task keeps serving.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from service_helpers import EXTRA_TASK, REPO, TASKS, _variant, build_library, stop_server, subprocess_env

from adapters_store import Store, digest_of
from adapters_store.errors import BadSignatureDocument
from policylib.errors import ConfigError, RemoteUntrustedAdapter
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.protection import check_protected, unprotected_endpoints
from policylib.trust import load_private_key, sign_adapter

ROBOT = "rt"
OBS = [0.1] * 39
FAKE_BASE = "sha256:" + "0" * 64


def policylib_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m policylib ARGS`` in a subprocess, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "policylib", *args],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def start(store: Path, log: Path, *args: str) -> subprocess.Popen:
    """``policylib serve --store STORE --robot rt ARGS`` in a subprocess, output to ``log``."""
    cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(store), "--robot", ROBOT, *args]
    with open(log, "ab") as out:
        return subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=out, stderr=subprocess.STDOUT)


def wait_for_log(log: Path, text: str, proc: subprocess.Popen, timeout: float = 60.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        content = log.read_text(errors="replace") if log.exists() else ""
        if text in content:
            return content
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise AssertionError(f"{text!r} not in the server log:\n{log.read_text(errors='replace')[-3000:]}")


class Keys:
    """Signing keys made with ``policylib keys generate``: alice and bob trusted, mallory not."""

    def __init__(self, root: Path) -> None:
        self.trusted = root / "trusted"
        self.other = root / "other"
        for name, where in (("alice", self.trusted), ("bob", self.trusted), ("mallory", self.other)):
            proc = policylib_cli("keys", "generate", name, "--out", str(where))
            assert proc.returncode == 0, proc.stderr
            assert f"{where / name}.key" in proc.stdout and f"{where / name}.pub" in proc.stdout
        self.alice = load_private_key(self.trusted / "alice.key")
        self.mallory = load_private_key(self.other / "mallory.key")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The test store (tasks signed with the DEMO key only), keys, the PKI, and extra adapters."""
    root = tmp_path_factory.mktemp("trust")
    lib = build_library(root / "lib")
    keys = Keys(root / "keys")
    port = zconfig.free_port()
    proc = policylib_cli("secure", "init", str(root / "pki"), "--robot", ROBOT, "--port", str(port))
    assert proc.returncode == 0, proc.stderr
    pki = root / "pki"
    return {"root": root, "lib": lib, "keys": keys, "pki": pki, "port": port}


def _sign_reach_with_add_adapter(world) -> None:
    """Sign TASKS[0] with alice through ``policylib sign`` and store it with ``add-adapter --signature``."""
    lib, keys, root = world["lib"], world["keys"], world["root"]
    f = root / "reach.safetensors"
    f.write_bytes(lib.bundles[TASKS[0]])
    proc = policylib_cli("sign", str(f), "--key", str(keys.trusted / "alice.key"), "--task", TASKS[0])
    assert proc.returncode == 0, proc.stderr
    sig = root / "reach.sig"
    assert sig.is_file() and json.loads(sig.read_bytes())["statement"]["signer"] == "alice"
    args = ["add-adapter", str(f), "--task", TASKS[0], "--store", str(lib.store_dir), "--signature", str(sig)]
    proc = policylib_cli(*args)
    assert proc.returncode == 0, proc.stderr


def _store_select_cases(world) -> dict[str, str]:
    """Adapters in the store whose signatures are wrong for select: task -> expected reason."""
    lib, keys = world["lib"], world["keys"]
    store = Store(lib.store_dir)
    cases = {}

    def add(task: str, scale: float, signer=None, name="x", signed_task=None, base=None) -> None:
        bundle = _variant(lib.bundles[TASKS[1]], task, scale)
        digest = str(store.add_adapter(bundle, task).digest)
        if signer is not None:
            doc = sign_adapter(signer, name, digest, signed_task or task, base or lib.base)
            store.add_signature(digest, doc)

    add("unsigned-v3", 1.1)
    cases["unsigned-v3"] = "has no signature"
    add("mallory-v3", 1.2, keys.mallory, "mallory")
    cases["mallory-v3"] = "signed by 'mallory' .* which is not trusted"
    add("otherbase-v3", 1.3, keys.alice, "alice", base=FAKE_BASE)
    cases["otherbase-v3"] = "covers base sha256:0000"
    add("othertask-v3", 1.4, keys.alice, "alice", signed_task="another-task-v3")
    cases["othertask-v3"] = "covers task 'another-task-v3', not 'othertask-v3'"
    cases[TASKS[1]] = "DEMO-policylib-demo.* which is not trusted"  # signed by the DEMO key only
    return cases


def start_trusting(world, trusted: Path, log: Path, *args: str) -> tuple[subprocess.Popen, str]:
    """The module's robot with the server config of ``secure init`` and ``--trust TRUSTED``,
    once it serves; returns the process and its log so far."""
    zenoh_config = str(world["pki"] / "server.json5")
    proc = start(world["lib"].store_dir, log, "--zenoh-config", zenoh_config, "--trust", str(trusted), *args)
    return proc, wait_for_log(log, f"serving robot {ROBOT}", proc)  # a client session needs the listener up


@pytest.fixture(scope="module")
def server(world):
    _sign_reach_with_add_adapter(world)
    world["select_cases"] = _store_select_cases(world)
    log = world["root"] / "rt.log"
    proc, _ = start_trusting(world, world["keys"].trusted, log, "--task", TASKS[0])
    handle = {"proc": proc, "log": log}
    yield handle
    stop_server(handle["proc"])  # the restart test replaces the process


def role_client(world, role: str) -> PolicyClient:
    return PolicyClient(ROBOT, zenoh.Config.from_file(str(world["pki"] / f"{role}.json5")), timeout=10.0)


@pytest.fixture(scope="module")
def operator(world, server):
    with role_client(world, "operator") as c:
        c.wait_ready(timeout=60)
        yield c


def assert_still_serving(client: PolicyClient, task: str) -> None:
    assert client.act(OBS).task == task
    assert client.status().active_task == task


# --------------------------------------------------------------------------- the trust policy


def test_status_names_the_signer_and_the_trust_policy(operator):
    st = operator.status()
    assert st.trust_policy is True
    assert (st.active_task, st.signer) == (TASKS[0], "alice")


def _push_cases(world) -> list[tuple[str, bytes | None, str]]:
    lib, keys = world["lib"], world["keys"]
    extra = lib.extra_bundle
    digest = str(digest_of(extra))
    other = str(digest_of(lib.bundles[TASKS[1]]))
    return [
        ("unsigned", None, "has no signature"),
        ("untrusted key", sign_adapter(keys.mallory, "mallory", digest, EXTRA_TASK, lib.base), "not trusted"),
        ("other digest", sign_adapter(keys.alice, "alice", other, EXTRA_TASK, lib.base), f"covers adapter {other}"),
        ("other base", sign_adapter(keys.alice, "alice", digest, EXTRA_TASK, FAKE_BASE), "covers base"),
        ("other task", sign_adapter(keys.alice, "alice", digest, "reach-v3", lib.base), "covers task 'reach-v3'"),
    ]


def test_push_of_untrusted_adapters_is_refused(world, operator):
    with role_client(world, "trainer") as trainer:
        trainer.wait_ready(timeout=30)
        for _what, signature, reason in _push_cases(world):
            with pytest.raises(RemoteUntrustedAdapter, match=f"untrusted_adapter: .*{reason}"):
                trainer.add_adapter(EXTRA_TASK, world["lib"].extra_bundle, signature=signature)
            assert_still_serving(operator, TASKS[0])
    assert EXTRA_TASK not in operator.status().tasks  # nothing was stored


def test_select_of_untrusted_adapters_is_refused(world, operator):
    for task, reason in world["select_cases"].items():
        with pytest.raises(RemoteUntrustedAdapter, match=f"untrusted_adapter: .*{reason}"):
            operator.select(task)
        assert_still_serving(operator, TASKS[0])


def test_prefetch_verifies_as_a_select_and_keeps_the_active_task(world, operator):
    cases = world["select_cases"]
    with role_client(world, "supervisor") as supervisor:  # the supervisor's role may prefetch
        reply = supervisor.prefetch([*cases, TASKS[0]])
    *refused, signed = reply.results
    for r, (task, reason) in zip(refused, cases.items(), strict=True):
        assert (r.task, r.ok, r.error, r.adapter) == (task, False, "untrusted_adapter", None)
        assert re.search(reason, r.message), r.message
    assert (signed.ok, signed.source, signed.adapter) == (True, "cached", world["lib"].adapters[TASKS[0]])
    assert (reply.active_task, reply.adapter) == (TASKS[0], world["lib"].adapters[TASKS[0]])
    assert_still_serving(operator, TASKS[0])
    assert not set(cases) & set(operator.status().cached_tasks)  # nothing refused reached the cache


def test_the_store_refuses_a_signature_about_another_adapter(world):
    store = Store(world["lib"].store_dir)
    lib = world["lib"]
    other = sign_adapter(world["keys"].alice, "alice", lib.adapters[TASKS[2]], TASKS[0], lib.base)
    with pytest.raises(BadSignatureDocument, match="is about adapter"):
        store.add_signature(lib.adapters[TASKS[0]], other)


def push_signed_by_alice(world, task: str, scale: float) -> tuple[str, str]:
    """Push a variant of TASKS[0] for ``task``, signed by alice, through ``adapters/add`` as the
    trainer; returns its digest and the digest the robot's reply names."""
    lib = world["lib"]
    bundle = _variant(lib.bundles[TASKS[0]], task, scale)
    digest = str(digest_of(bundle))
    signature = sign_adapter(world["keys"].alice, "alice", digest, task, lib.base)
    with role_client(world, "trainer") as trainer:
        return digest, trainer.add_adapter(task, bundle, signature=signature).adapter


def test_signed_adapter_is_accepted_through_adapters_add(world, operator):
    digest, stored = push_signed_by_alice(world, "signed-v3", 2.0)
    assert stored == digest
    ack = operator.select("signed-v3")
    assert ack.adapter == digest
    assert operator.act(OBS, task="signed-v3").adapter == digest
    assert operator.status().signer == "alice"
    operator.select(TASKS[0])


def test_push_sign_key_cli_then_select(world, operator):
    task = "door-open-v3"  # its own task, so the refused pushes of EXTRA_TASK hold in any order
    bundle = _variant(world["lib"].extra_bundle, task, 2.5)
    f = world["root"] / "pushed.safetensors"
    f.write_bytes(bundle)
    proc = policylib_cli(
        "push",
        str(f),
        "--task",
        task,
        "--robot",
        ROBOT,
        "--zenoh-config",
        str(world["pki"] / "trainer.json5"),
        "--sign-key",
        str(world["keys"].trusted / "alice.key"),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(digest_of(bundle))
    assert operator.select(task).adapter == proc.stdout.strip()
    assert operator.act(OBS, task=task).task == task
    operator.select(TASKS[0])


def test_adapters_show_names_the_signers(world, server):
    proc = policylib_cli("adapters", "show", TASKS[0], "--store", str(world["lib"].store_dir))
    assert proc.returncode == 0, proc.stderr
    signers = next(line for line in proc.stdout.splitlines() if line.startswith("signers:"))
    assert "alice (ed25519:" in signers and "DEMO-policylib-demo (ed25519:" in signers
    proc = policylib_cli("adapters", "show", "unsigned-v3", "--store", str(world["lib"].store_dir), "--json")
    assert json.loads(proc.stdout)["signatures"] == []


def test_add_adapter_refuses_a_signature_of_another_digest(world):
    lib, root = world["lib"], world["root"]
    f, sig = root / "push.safetensors", root / "wrong.sig"
    f.write_bytes(lib.bundles[TASKS[1]])
    sig.write_bytes(sign_adapter(world["keys"].alice, "alice", lib.adapters[TASKS[0]], TASKS[1], lib.base))
    proc = policylib_cli(
        "add-adapter", str(f), "--task", TASKS[1], "--store", str(lib.store_dir), "--signature", str(sig)
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"error: the signature covers adapter {lib.adapters[TASKS[0]]}, not ")


def test_restart_without_a_key_makes_its_adapters_unselectable(world, server, operator):
    """The robot restarts trusting bob only: alice's adapters, the persisted one too, are refused.

    It pushes and selects its own alice-signed adapter, and puts the module's server back as
    it was at the end, so it holds in any order and on any test worker.
    """
    keys, task = world["keys"], "restart-v3"
    digest, _ = push_signed_by_alice(world, task, 3.0)
    assert operator.select(task).adapter == digest  # persisted as the active task
    bob_only = world["root"] / "trusted-bob"
    bob_only.mkdir(exist_ok=True)
    shutil.copy(keys.trusted / "bob.pub", bob_only / "bob.pub")
    assert stop_server(server["proc"]) == 0
    server["proc"], text = start_trusting(world, bob_only, world["root"] / "rt-restart.log")
    try:
        with role_client(world, "operator") as client:
            st = client.wait_ready(timeout=60)
            assert st.active_task is None and st.trust_policy  # the persisted task was not restored
            for name in (task, TASKS[0]):
                with pytest.raises(RemoteUntrustedAdapter, match="signed by 'alice' .* not trusted .*bob"):
                    client.select(name)
        assert "could not restore the last active task" in text
        assert "signed by 'alice'" in text and "which is not trusted (trusted: bob (ed25519:" in text
    finally:
        assert stop_server(server["proc"]) == 0
        server["proc"], _ = start_trusting(world, keys.trusted, server["log"])
    assert operator.wait_ready(timeout=60).active_task == task  # alice trusted again: restored
    operator.select(TASKS[0])
    assert_still_serving(operator, TASKS[0])


# --------------------------------------------------------------------------- protected mode and keys


def test_serve_refuses_a_non_loopback_listener_without_tls(world):
    endpoint = f"tcp/0.0.0.0:{zconfig.free_port()}"
    proc = policylib_cli("serve", "--store", str(world["lib"].store_dir), "--robot", "rp", "--listen", endpoint)
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: refusing to serve on {endpoint} without mutual TLS")
    assert "policylib secure init" in last and "--insecure" in last


def test_serve_insecure_starts_with_a_warning(world):
    port = zconfig.free_port()
    log = world["root"] / "insecure.log"
    cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(world["lib"].store_dir), "--robot", "ri"]
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            [*cmd, "--listen", f"tcp/0.0.0.0:{port}", "--insecure", "--task", TASKS[0]],
            cwd=REPO,
            env=subprocess_env(),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        with PolicyClient("ri", zconfig.client_config([zconfig.tcp_endpoint(port)])) as c:
            assert c.wait_ready(timeout=60).trust_policy is False
            assert c.act(OBS).task == TASKS[0]
        text = wait_for_log(log, "serving robot ri", proc)
    finally:
        assert stop_server(proc) == 0
    assert f"serving WITHOUT protection on tcp/0.0.0.0:{port} (--insecure)" in text
    assert text.count("no trust policy: adapters are not verified") == 1


def test_protected_mode_rules(world):
    def conf(**keys) -> zenoh.Config:
        c = zenoh.Config.from_file(str(world["pki"] / "server.json5"))
        for k, v in keys.items():
            c.insert_json5(k.replace("__", "/"), json.dumps(v))
        return c

    assert unprotected_endpoints(conf()) == []  # tls + mTLS on loopback
    assert unprotected_endpoints(conf(listen__endpoints=["tls/0.0.0.0:7447"])) == []  # tls + mTLS anywhere
    no_mtls = conf(listen__endpoints=["tls/10.1.2.3:7447"], transport__link__tls__enable_mtls=False)
    assert unprotected_endpoints(no_mtls) == ["tls/10.1.2.3:7447"]
    for local in ("tcp/127.0.0.1:1", "tcp/127.9.9.9:1", "tcp/[::1]:1", "tcp/localhost:1", "unixsock-stream//tmp/s"):
        assert unprotected_endpoints(zconfig.server_config(listen=[local])) == [], local
    assert unprotected_endpoints(zconfig.build_config("peer")) == ["tcp/[::]:0"]  # zenoh's default listener
    client = zconfig.build_config("client", connect=["tcp/192.168.1.20:7447"])
    assert unprotected_endpoints(client) == ["tcp/192.168.1.20:7447"]
    assert unprotected_endpoints(zconfig.build_config("client", connect=["tls/192.168.1.20:7447"])) == []
    with pytest.raises(ConfigError, match="refusing to serve on tcp/192.168.1.20:7447 .*--insecure"):
        check_protected(client)
    assert check_protected(client, insecure=True) == ["tcp/192.168.1.20:7447"]


def test_keys_generate_refuses_to_overwrite(tmp_path):
    assert policylib_cli("keys", "generate", "carol", "--out", str(tmp_path)).returncode == 0
    before = (tmp_path / "carol.key").read_bytes()
    proc = policylib_cli("keys", "generate", "carol", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: refusing to overwrite existing key file")
    assert (tmp_path / "carol.key").read_bytes() == before
    assert (tmp_path / "carol.key").stat().st_mode & 0o777 == 0o600


def test_secure_init_refuses_to_overwrite(world):
    proc = policylib_cli("secure", "init", str(world["pki"]), "--robot", ROBOT)
    assert proc.returncode == 2 and proc.stderr.startswith("error: refusing to overwrite")


def test_shipped_library_is_signed_with_the_demo_key():
    from policylib.library import LIBRARY_DIR, read_listing
    from policylib.library.seed import library_signatures
    from policylib.library.signing import DEMO_PUBLIC_KEY
    from policylib.trust import TrustSet

    listing = read_listing(LIBRARY_DIR)
    trust = TrustSet.from_paths([DEMO_PUBLIC_KEY])
    for task, entry in listing["tasks"].items():
        docs = library_signatures(entry["adapter"])
        signed = trust.verify(
            docs[0], adapter_digest=entry["adapter"], task=task, base_digest=listing["base"]["digest"]
        )
        assert signed.statement.signer == "DEMO-policylib-demo"
    readme = (DEMO_PUBLIC_KEY.parent / "README.txt").read_text()
    assert "DEMO KEY" in readme and "NEVER TRUST IN PRODUCTION" in readme


def test_finetune_sign_key_is_checked_before_training(world, tmp_path):
    key = str(world["keys"].trusted / "bob.key")
    args = ["finetune", "--task", "reach-v3", "--out", str(tmp_path / "run"), "--rank", "8"]
    proc = policylib_cli(*args, "--sign-key", str(tmp_path / "missing.key"))
    assert proc.returncode == 2 and "missing.key does not exist" in proc.stderr
    proc = policylib_cli(*args[:-2], "--mode", "full", "--sign-key", key)
    assert proc.returncode == 2 and "--sign-key signs a LoRA adapter" in proc.stderr
    assert not (tmp_path / "run").exists()
