"""Attacks on a deployment set up as README "Deploy" says (``secure init``, mutual TLS, ACL,
``serve --trust``): real ``policylib`` processes, real Zenoh sessions over mutual TLS on
127.0.0.1, keys, certificates, FIFOs and device links made in the test.

- a select by digest cannot launder a signature onto another task, at select and at restart;
- the signer's name is the trust set's: a statement naming another signer is refused;
- a statement dated in the future beyond the clock skew is refused, and says so;
- ``--trust`` with the DEMO key starts with a warning;
- key, config and certificate files are read bounded: a FIFO or ``/dev/zero`` is a start
  error, never a hang or a MemoryError;
- a client-mode server is held to protected mode like any other;
- a select over a FIFO, malformed or traversal ref replies a typed store error;
- ``secure init`` and ``keys generate`` make private directories under ``umask 000``.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
import zenoh
from service_helpers import REPO, TASKS, _variant, build_library, stop_server, subprocess_env
from test_trust_wiring import Keys, policylib_cli, wait_for_log

from adapters_store import Store, digest_of
from policylib.errors import RemoteStorageError, RemoteUntrustedAdapter
from policylib.library.signing import DEMO_PUBLIC_KEY
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient
from policylib.trust import load_private_key, sign_adapter

ROBOT = "ra"
OBS = [0.1] * 39
SIGNED_TASK, OTHER_TASK = "drawer-open-v3", "peg-unplug-side-v3"


def serve(store: Path, log: Path, *args: str, robot: str = ROBOT) -> subprocess.Popen:
    """``policylib serve --store STORE --robot ROBOT ARGS`` in a subprocess, output to ``log``."""
    cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(store), "--robot", robot, *args]
    with open(log, "ab") as out:
        return subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=out, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("attacks")
    lib = build_library(root / "lib")
    keys = Keys(root / "keys")
    proc = policylib_cli("secure", "init", str(root / "pki"), "--robot", ROBOT, "--port", str(zconfig.free_port()))
    assert proc.returncode == 0, proc.stderr
    return {"root": root, "lib": lib, "keys": keys, "pki": root / "pki", "store": Store(lib.store_dir)}


def start_robot(world, log_name: str) -> subprocess.Popen:
    conf = str(world["pki"] / "server.json5")
    log = world["root"] / log_name
    proc = serve(world["lib"].store_dir, log, "--zenoh-config", conf, "--trust", str(world["keys"].trusted))
    wait_for_log(log, f"serving robot {ROBOT}", proc)
    return proc


@pytest.fixture(scope="module")
def server(world):
    handle = {"proc": start_robot(world, "ra.log")}
    yield handle
    stop_server(handle["proc"])


def role_client(world, role: str) -> PolicyClient:
    return PolicyClient(ROBOT, zenoh.Config.from_file(str(world["pki"] / f"{role}.json5")), timeout=10.0)


@pytest.fixture(scope="module")
def operator(world, server):
    with role_client(world, "operator") as c:
        c.wait_ready(timeout=60)
        yield c


def stored_variant(world, task: str, scale: float) -> str:
    """A new adapter derived from TASKS[0], stored under ``task`` (no signature); its digest."""
    bundle = _variant(world["lib"].bundles[TASKS[0]], task, scale)
    return str(world["store"].add_adapter(bundle, task).digest)


# --------------------------------------------------------------------------- the trust policy


def test_a_digest_select_serves_only_a_task_a_trusted_statement_names(world, server, operator):
    store, alice, base = world["store"], world["keys"].alice, world["lib"].base
    digest = stored_variant(world, SIGNED_TASK, 5.0)
    store.add_signature(digest, sign_adapter(alice, "alice", digest, SIGNED_TASK, base))
    store.add_adapter(store.get(digest), OTHER_TASK)  # what `add-adapter --force` does
    store.remove_ref(SIGNED_TASK)
    assert store.tasks_for(digest) == [OTHER_TASK]
    with pytest.raises(RemoteUntrustedAdapter, match=f"covers task '{SIGNED_TASK}', not '{OTHER_TASK}'"):
        operator.select(OTHER_TASK)
    for spelled in (digest.upper(), digest[:20], digest):  # any spelling of the digest
        ack = operator.select(spelled)
        assert (ack.task, ack.adapter) == (SIGNED_TASK, digest)  # the signed task, never the ref's
    st = operator.status()
    assert (st.active_task, st.adapter, st.signer) == (SIGNED_TASK, digest, "alice")
    assert operator.act(OBS, task=SIGNED_TASK).adapter == digest
    stop_server(server["proc"])  # a restart restores the adapter as the signed task
    server["proc"] = start_robot(world, "ra-restart.log")
    st = operator.wait_ready(timeout=60)
    assert (st.active_task, st.adapter, st.signer) == (SIGNED_TASK, digest, "alice")
    untrusted = stored_variant(world, "mallory-only-v3", 5.5)
    store.add_signature(untrusted, sign_adapter(world["keys"].mallory, "mallory", untrusted, "mallory-only-v3", base))
    with pytest.raises(RemoteUntrustedAdapter, match="signed by 'mallory' .* which is not trusted"):
        operator.select(untrusted)
    assert operator.status().active_task == SIGNED_TASK


def test_a_statement_must_name_its_keys_signer(world, operator):
    """bob's key is trusted as bob: a statement it signed that declares ``alice`` is refused."""
    lib, root = world["lib"], world["root"]
    task = "bob-as-alice-v3"
    f = root / "bob.safetensors"
    f.write_bytes(_variant(lib.bundles[TASKS[0]], task, 6.0))
    bob_key = str(world["keys"].trusted / "bob.key")
    proc = policylib_cli("sign", str(f), "--key", bob_key, "--signer", "alice", "--task", task)
    assert proc.returncode == 0, proc.stderr
    sig = f.with_suffix(".sig")
    add = ("add-adapter", str(f), "--task", task, "--force", "--store", str(lib.store_dir), "--signature", str(sig))
    proc = policylib_cli(*add)
    assert proc.returncode == 0, proc.stderr
    with pytest.raises(
        RemoteUntrustedAdapter, match="declares signer 'alice', but its key ed25519:.* trusted as 'bob'"
    ):
        operator.select(task)
    bob = load_private_key(world["keys"].trusted / "bob.key")
    pushed = _variant(lib.bundles[TASKS[0]], "bob-pushed-v3", 6.5)
    doc = sign_adapter(bob, "alice", str(digest_of(pushed)), "bob-pushed-v3", lib.base)
    with role_client(world, "trainer") as trainer, pytest.raises(RemoteUntrustedAdapter, match="trusted as 'bob'"):
        trainer.add_adapter("bob-pushed-v3", pushed, signature=doc)
    digest = str(digest_of(f.read_bytes()))
    world["store"].add_signature(digest, sign_adapter(bob, "bob", digest, task, lib.base))
    operator.select(task)
    assert operator.status().signer == "bob"
    show = ("adapters", "show", task, "--store", str(lib.store_dir))
    signers = next(ln for ln in policylib_cli(*show).stdout.splitlines() if ln.startswith("signers:"))
    assert signers.count("declared, not verified") == 2  # without a trust set, only what statements say
    proc = policylib_cli(*show, "--trust", str(world["keys"].trusted), "--json")
    assert proc.returncode == 0, proc.stderr
    sigs = {(s["signer"], s["verified"]): s.get("refused", "") for s in json.loads(proc.stdout)["signatures"]}
    assert sigs[("bob", "bob")] == ""
    assert "declares signer 'alice', but its key" in sigs[("alice", None)]


def test_a_statement_dated_in_the_future_is_refused(world, operator):
    lib, alice = world["lib"], world["keys"].alice
    now = datetime.now(timezone.utc)
    with role_client(world, "trainer") as trainer:
        for task, when, refused in (
            ("future-v3", now + timedelta(days=1), True),
            ("skew-v3", now + timedelta(seconds=60), False),
        ):
            bundle = _variant(lib.bundles[TASKS[0]], task, 7.0 if refused else 7.5)
            doc = sign_adapter(alice, "alice", str(digest_of(bundle)), task, lib.base, time=when)
            if refused:
                with pytest.raises(
                    RemoteUntrustedAdapter, match=r"in the future: more than the allowed clock skew of 300 s"
                ):
                    trainer.add_adapter(task, bundle, signature=doc)
            else:
                assert trainer.add_adapter(task, bundle, signature=doc).adapter == str(digest_of(bundle))
    assert "future-v3" not in operator.status().tasks
    assert operator.select("skew-v3").task == "skew-v3"


def test_select_over_a_broken_ref_replies_a_typed_store_error(world, operator):
    tasks_dir = world["lib"].store_dir / "refs" / "tasks"
    record = json.loads((tasks_dir / f"{TASKS[1]}.json").read_text())
    broken = {
        "fifo-ref-v3": "a FIFO, not a regular file",
        "garbage-ref-v3": "is malformed",
        "traversal-ref-v3": "is malformed: invalid digest 'sha256:../../../etc/passwd'",
        "link-ref-v3": "is a symbolic link",
    }
    os.mkfifo(tasks_dir / "fifo-ref-v3.json")
    (tasks_dir / "garbage-ref-v3.json").write_text("{not json")
    (tasks_dir / "traversal-ref-v3.json").write_text(json.dumps({**record, "digest": "sha256:../../../etc/passwd"}))
    (tasks_dir / "link-ref-v3.json").symlink_to("/etc/passwd")
    try:
        before = operator.status().active_task
        for task, reason in broken.items():
            with pytest.raises(RemoteStorageError, match=f"storage_error: .*{reason}"):
                operator.select(task)
            assert operator.status().active_task == before
        assert operator.status().errors_by_code.get("internal") is None
    finally:
        for task in broken:
            (tasks_dir / f"{task}.json").unlink()


def test_serve_warns_when_it_trusts_the_demo_key(world, tmp_path):
    log = tmp_path / "demo.log"
    listen = zconfig.tcp_endpoint(zconfig.free_port())
    proc = serve(world["lib"].store_dir, log, "--listen", listen, "--trust", str(DEMO_PUBLIC_KEY), robot="rdemo")
    try:
        text = wait_for_log(log, "serving robot rdemo", proc)
    finally:
        assert stop_server(proc) == 0
    assert "--trust includes the DEMO public key DEMO-policylib-demo (ed25519:" in text
    assert "anyone can sign an adapter this robot accepts" in text


# --------------------------------------------------------------------------- bounded reads of key and config files


def _device_and_fifo(directory: Path, name: str) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    zero, fifo = directory / f"zero-{name}", directory / f"fifo-{name}"
    zero.symlink_to("/dev/zero")
    os.mkfifo(fifo)
    return zero, fifo


def _start_error(*args: str) -> str:
    """The last stderr line of a command that must refuse to start (exit 2), not hang or crash."""
    proc = policylib_cli(*args, timeout=60)  # a hang is a TimeoutExpired: the test fails
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "MemoryError" not in proc.stderr
    return proc.stderr.strip().splitlines()[-1]


def test_trust_keys_are_read_bounded(world, tmp_path):
    listen = ("--listen", zconfig.tcp_endpoint(zconfig.free_port()))
    store = ("--store", str(world["lib"].store_dir))
    for kind, what in (("zero", "a character device"), ("fifo", "a FIFO")):
        trust = tmp_path / f"trust-{kind}"
        trust.mkdir()
        (trust / "alice.pub").write_bytes((world["keys"].trusted / "alice.pub").read_bytes())
        if kind == "zero":
            (trust / "evil.pub").symlink_to("/dev/zero")
        else:
            os.mkfifo(trust / "evil.pub")
        last = _start_error("serve", *store, "--robot", f"rb{kind}", *listen, "--trust", str(trust))
        assert last == f"error: cannot read public key file {trust / 'evil.pub'}: it is {what}, not a regular file"


def test_signing_keys_are_read_bounded(world, tmp_path):
    adapter = tmp_path / "a.safetensors"
    adapter.write_bytes(world["lib"].bundles[TASKS[0]])
    zero, fifo = _device_and_fifo(tmp_path / "keys", "alice.key")
    for key, what in ((zero, "a character device"), (fifo, "a FIFO")):
        last = _start_error("sign", str(adapter), "--key", str(key))
        assert last == f"error: cannot read private key file {key}: it is {what}, not a regular file"
    assert not adapter.with_suffix(".sig").exists()


def test_zenoh_configs_and_their_certificates_are_read_bounded(world, tmp_path):
    store = ("--store", str(world["lib"].store_dir), "--robot", "rc")
    zero, fifo = _device_and_fifo(tmp_path / "conf", "server.json5")
    for conf, what in ((zero, "a character device"), (fifo, "a FIFO")):
        last = _start_error("serve", *store, "--zenoh-config", str(conf))
        assert last == f"error: cannot read zenoh config file {conf}: it is {what}, not a regular file"
    ca_fifo = tmp_path / "ca-fifo.pem"
    os.mkfifo(ca_fifo)
    text = (world["pki"] / "server.json5").read_text()
    ca = zenoh.Config.from_file(str(world["pki"] / "server.json5")).get_json("transport/link/tls/root_ca_certificate")
    bad = tmp_path / "server-fifo-ca.json5"
    bad.write_text(text.replace(json.loads(ca), str(ca_fifo)))
    last = _start_error("serve", *store, "--zenoh-config", str(bad))
    assert (
        last
        == f"error: cannot read root_ca_certificate file (named by {bad}) {ca_fifo}: it is a FIFO, not a regular file"
    )


# --------------------------------------------------------------------------- protected mode in every mode


def test_a_client_mode_server_may_not_listen_beyond_loopback(world, tmp_path):
    store = ("--store", str(world["lib"].store_dir), "--robot", "rclient")
    router = zconfig.tcp_endpoint(zconfig.free_port())
    exposed = f"tcp/0.0.0.0:{zconfig.free_port()}"
    last = _start_error("serve", *store, "--mode", "client", "--connect", router, "--listen", exposed)
    assert last.startswith(f"error: refusing to serve on {exposed} without mutual TLS")
    conf = tmp_path / "client.json5"
    conf.write_text(
        json.dumps({"mode": "client", "connect": {"endpoints": [router]}, "listen": {"endpoints": [exposed]}})
    )
    last = _start_error("serve", *store, "--zenoh-config", str(conf))
    assert last.startswith(f"error: refusing to serve on {exposed} without mutual TLS")
    from policylib.serve.protection import unprotected_endpoints

    on_loopback = zconfig.build_config("client", connect=[router], listen=["tcp/127.0.0.1:0"])
    assert unprotected_endpoints(on_loopback) == []


# --------------------------------------------------------------------------- private directories


def test_secure_init_and_keys_generate_make_private_directories_under_umask_000(tmp_path):
    def run_umask0(*args: str) -> None:
        proc = subprocess.run(
            [sys.executable, "-m", "policylib", *args],
            cwd=REPO,
            env=subprocess_env(),
            capture_output=True,
            text=True,
            timeout=120,
            preexec_fn=lambda: os.umask(0),
        )
        assert proc.returncode == 0, proc.stderr

    run_umask0("keys", "generate", "carol", "--out", str(tmp_path / "k" / "nested"))
    run_umask0("secure", "init", str(tmp_path / "p" / "nested"), "--robot", "ru")
    for d in (tmp_path / "k", tmp_path / "k" / "nested", tmp_path / "p", tmp_path / "p" / "nested"):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d
    assert stat.S_IMODE((tmp_path / "k" / "nested" / "carol.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "p" / "nested" / "ca.key").stat().st_mode) == 0o600


def test_zenoh_config_file_errors_are_typed(tmp_path):
    from policylib.errors import ConfigError

    bad_yaml, good_yaml, latin, no_ca = (tmp_path / n for n in ("b.yaml", "g.yaml", "l.json5", "n.json5"))
    bad_yaml.write_text("mode: [client,\n")
    good_yaml.write_text("mode: client\nconnect:\n  endpoints: ['tcp/127.0.0.1:7447']\n")
    latin.write_bytes(b'{"mode": "\xff"}')
    no_ca.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(tmp_path / "ca.pem")}}}}))
    with pytest.raises(ConfigError, match=f"cannot read the zenoh config {bad_yaml}: not YAML"):
        zconfig.server_config(config_file=bad_yaml)
    with pytest.raises(ConfigError, match=f"cannot read the zenoh config {latin}: 'utf-8' codec"):
        zconfig.server_config(config_file=latin)
    with pytest.raises(ConfigError, match=r"root_ca_certificate file \(named by .*n.json5\) .*ca.pem does not exist"):
        zconfig.server_config(config_file=no_ca)
    assert zconfig.config_mode(zconfig.server_config(config_file=good_yaml)) == "client"


def test_robots_plans_and_hyperparameter_files_are_read_bounded(tmp_path):
    from policylib.errors import ConfigError
    from policylib.serve.process import read_robots_file
    from policylib.sweep.plan import load_plan as load_sweep_plan
    from policylib.train.hyperparams import load_hyperparams
    from supervisor.api import PlanError
    from supervisor.api import load_plan as load_supervisor_plan

    zero, fifo = _device_and_fifo(tmp_path, "f.yaml")
    for path, what in ((zero, "a character device"), (fifo, "a FIFO")):
        with pytest.raises(ConfigError, match=f"cannot read robots file {path}: it is {what}"):
            read_robots_file(path)
        with pytest.raises(ConfigError, match=f"cannot read hyperparameters file {path}: it is {what}"):
            load_hyperparams("reach-v3", path)
        with pytest.raises(ConfigError, match=f"cannot read plan file {path}: it is {what}"):
            load_sweep_plan(path, tmp_path / "runs")
        with pytest.raises(PlanError, match=f"cannot read plan {path}: it is {what}"):
            load_supervisor_plan(path)
